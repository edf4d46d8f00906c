"""`SceneSpec`: a house as plain, JSON-serialisable data (rooms, walls, doors, objects, lights).

Why plain data: a house can then be saved, inspected, diffed and replayed without the generator, and the
simulator, the occupancy grid and the pictures all read the same record.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

SPEC_VERSION = 1


class SceneSpecError(ValueError):
    """A SceneSpec JSON that cannot be read; the message names the file and the problem."""


@dataclass
class Room:
    room_id: int
    room_type: str
    x0: float
    y0: float
    x1: float
    y1: float
    floor_texture: str = "wood"
    wall_texture: str = "plaster"

    @property
    def center(self) -> tuple[float, float]:
        return ((self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2)

    def contains(self, x: float, y: float) -> bool:
        return self.x0 <= x <= self.x1 and self.y0 <= y <= self.y1


@dataclass
class Wall:
    """An axis-aligned wall piece from (x0, y0) to (x1, y1), centred on that segment."""

    x0: float
    y0: float
    x1: float
    y1: float
    thickness: float
    height: float


@dataclass
class Door:
    x: float
    y: float
    width: float
    horizontal: bool  # True when the door is in a wall along x
    rooms: tuple[int, int]


@dataclass
class ObjectSpec:
    """A placed model: `yaw` rotates the canonical model (front -Y) about +Z; `scale` stretches it."""

    object_id: int
    category: str
    model_id: str
    room_id: int
    x: float
    y: float
    z: float
    yaw: float
    scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    size: tuple[float, float, float] = (1.0, 1.0, 1.0)  # scaled width, depth, height (metres)

    @property
    def is_goal_candidate(self) -> bool:
        return not self.category.startswith("distractor:")


@dataclass
class Light:
    x: float
    y: float
    z: float
    color: tuple[float, float, float]


@dataclass
class SceneSpec:
    seed: int
    width: float
    depth: float
    wall_height: float
    rooms: list[Room] = field(default_factory=list)
    walls: list[Wall] = field(default_factory=list)
    doors: list[Door] = field(default_factory=list)
    objects: list[ObjectSpec] = field(default_factory=list)
    lights: list[Light] = field(default_factory=list)
    library: str = "procedural"
    generator_version: int = 1
    version: int = SPEC_VERSION

    @property
    def scene_id(self) -> str:
        return f"house_{self.seed}"

    def categories(self) -> list[str]:
        return sorted({o.category for o in self.objects if o.is_goal_candidate})

    def objects_of(self, category: str) -> list[ObjectSpec]:
        return [o for o in self.objects if o.category == category]

    def room_at(self, x: float, y: float) -> Room | None:
        for room in self.rooms:
            if room.contains(x, y):
                return room
        return None

    def to_json(self) -> dict:
        return asdict(self)

    def dumps(self) -> str:
        return json.dumps(self.to_json(), indent=1)

    @classmethod
    def from_json(cls, data: dict) -> SceneSpec:
        try:
            if data.get("version") != SPEC_VERSION:
                raise SceneSpecError(f"SceneSpec version {data.get('version')!r} (expected {SPEC_VERSION})")
            return cls(
                seed=int(data["seed"]), width=float(data["width"]), depth=float(data["depth"]),
                wall_height=float(data["wall_height"]),
                rooms=[Room(**r) for r in data["rooms"]],
                walls=[Wall(**w) for w in data["walls"]],
                doors=[Door(**{**d, "rooms": tuple(d["rooms"])}) for d in data["doors"]],
                objects=[ObjectSpec(**{**o, "scale": tuple(o["scale"]), "size": tuple(o["size"])})
                         for o in data["objects"]],
                lights=[Light(**{**li, "color": tuple(li["color"])}) for li in data["lights"]],
                library=data.get("library", "procedural"), generator_version=int(data.get("generator_version", 1)),
            )
        except SceneSpecError:
            raise
        except (KeyError, TypeError, ValueError) as e:
            raise SceneSpecError(f"bad SceneSpec: {type(e).__name__}: {e}") from None

    @classmethod
    def load(cls, path: str | Path) -> SceneSpec:
        path = Path(path)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise SceneSpecError(f"no SceneSpec file at {path}") from None
        except json.JSONDecodeError as e:
            raise SceneSpecError(f"{path} is not valid JSON ({e})") from None
        if not isinstance(data, dict):
            raise SceneSpecError(f"{path} holds a {type(data).__name__}, expected a SceneSpec object")
        try:
            return cls.from_json(data)
        except SceneSpecError as e:
            raise SceneSpecError(f"{path}: {e}") from None

    def save(self, path: str | Path) -> None:
        from ..fileio import atomic_write_bytes

        atomic_write_bytes(Path(path), self.dumps().encode())

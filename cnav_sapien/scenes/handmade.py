"""Hand-made layouts with known geometry (a corridor, an L-shaped room), for tests and sanity checks."""

from __future__ import annotations

import math

from .spec import ObjectSpec, Room, SceneSpec, Wall

T, H = 0.1, 2.6


def _box_walls(x0: float, y0: float, x1: float, y1: float) -> list[Wall]:
    return [Wall(x0 - T / 2, y0, x1 + T / 2, y0, T, H), Wall(x0 - T / 2, y1, x1 + T / 2, y1, T, H),
            Wall(x0, y0, x0, y1, T, H), Wall(x1, y0, x1, y1, T, H)]


def _object(category: str, x: float, y: float, yaw: float, library: str = "procedural") -> ObjectSpec:
    from ..libraries import get_library

    info = get_library(library).models(category, "train")[0]
    return ObjectSpec(0, category, info.model_id, 0, x, y, 0.0, yaw, size=info.size)


def corridor_spec(length: float = 6.0, width: float = 1.2, category: str = "toilet", seed: int = 0) -> SceneSpec:
    """A straight corridor along +x with one object of `category` against its far end (x = length)."""
    obj = _object(category, 0.0, width / 2, -math.pi / 2)
    obj.x = round(length - T / 2 - obj.size[1] / 2 - 0.01, 4)
    return SceneSpec(seed=seed, width=length, depth=width, wall_height=H,
                     rooms=[Room(0, "bathroom", 0.0, 0.0, length, width, "tile")],
                     walls=_box_walls(0.0, 0.0, length, width), objects=[obj])


def l_room_spec(category: str = "plant", seed: int = 0) -> SceneSpec:
    """An L: a leg along x (x 0..4, y 0..1.2) and a leg along y (x 2.8..4, y 0..5); the object at the top."""
    walls = [
        Wall(-T / 2, 0.0, 4.0 + T / 2, 0.0, T, H),  # bottom
        Wall(0.0, 0.0, 0.0, 1.2, T, H),  # left end
        Wall(-T / 2, 1.2, 2.8 + T / 2, 1.2, T, H),  # top of the horizontal leg
        Wall(2.8, 1.2, 2.8, 5.0, T, H),  # inner side of the vertical leg
        Wall(4.0, 0.0, 4.0, 5.0, T, H),  # outer side
        Wall(2.8 - T / 2, 5.0, 4.0 + T / 2, 5.0, T, H),  # top
    ]
    obj = _object(category, 3.4, 0.0, 0.0)
    obj.y = round(5.0 - T / 2 - obj.size[1] / 2 - 0.01, 4)
    return SceneSpec(seed=seed, width=4.0, depth=5.0, wall_height=H,
                     rooms=[Room(0, "living_room", 0.0, 0.0, 4.0, 1.2), Room(1, "living_room", 2.8, 1.2, 4.0, 5.0)],
                     walls=walls, objects=[obj])

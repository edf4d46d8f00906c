"""Procedural houses from a seed: floor plan, walls with doorways, room types, furniture by room priors.

How a house is made (all from `numpy.random.default_rng(seed)`):
1. a rectangle is split recursively (binary space partition) into rooms no narrower than `min_room_m`;
2. rooms that share a wall are connected by doorways along a random spanning tree plus some extra doors;
3. room types follow area (largest: living room, then bedroom, kitchen; smallest: bathroom) so every
   house has a living room, bedroom and bathroom, and a kitchen when it has four rooms or more;
4. each room type draws furniture from its category priors (beds in bedrooms, toilets in bathrooms ...),
   wall-side objects back onto a wall, nothing overlaps and doorways stay clear;
5. objects whose goal region is not reachable from the main free space are removed (see `geodesic.py`).
Why priors: they make semantic search learnable, as in real houses (the paper's HM3D/MP3D scans).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from shapely.geometry import Polygon, box
from shapely.prepared import prep

from ..assets import AssetLibrary
from ..libraries import get_library
from ..splits import UNSEEN_MODEL_RANGES, house_range_of
from .spec import Door, Light, ObjectSpec, Room, SceneSpec, Wall

GENERATOR_VERSION = 2  # bump when houses from the same seed change (episode files record it)
RNG_STREAM = 1

# (category, probability, max count) per room type
ROOM_PRIORS: dict[str, tuple[tuple[str, float, int], ...]] = {
    "bedroom": (
        ("bed", 1.0, 1), ("chest_of_drawers", 0.7, 1), ("clothes", 0.5, 1), ("cabinet", 0.4, 1),
        ("chair", 0.5, 1), ("plant", 0.4, 1), ("tv_monitor", 0.3, 1), ("picture", 0.5, 1), ("cushion", 0.3, 1),
        ("distractor:lamp", 0.5, 1), ("distractor:rug", 0.4, 1),
    ),
    "bathroom": (
        ("toilet", 1.0, 1), ("sink", 0.9, 1), ("shower", 0.5, 1), ("bathtub", 0.5, 1), ("towel", 0.8, 1),
        ("cabinet", 0.2, 1), ("plant", 0.2, 1),
    ),
    "living_room": (
        ("sofa", 1.0, 1), ("tv_monitor", 0.8, 1), ("table", 0.7, 1), ("chair", 0.7, 2), ("plant", 0.7, 2),
        ("cushion", 0.5, 1), ("picture", 0.6, 1), ("fireplace", 0.4, 1), ("seating", 0.3, 1), ("stool", 0.3, 1),
        ("distractor:shelf", 0.4, 1), ("distractor:rug", 0.5, 1), ("distractor:lamp", 0.5, 1),
    ),
    "kitchen": (
        ("counter", 0.9, 1), ("table", 0.8, 1), ("chair", 0.9, 2), ("cabinet", 0.7, 1), ("sink", 0.6, 1),
        ("stool", 0.4, 1), ("plant", 0.3, 1), ("distractor:fridge", 0.7, 1),
    ),
    "office": (
        ("table", 1.0, 1), ("chair", 1.0, 1), ("cabinet", 0.6, 1), ("tv_monitor", 0.6, 1), ("plant", 0.5, 1),
        ("seating", 0.3, 1), ("distractor:shelf", 0.5, 1),
    ),
    "gym": (
        ("gym_equipment", 1.0, 2), ("seating", 0.5, 1), ("towel", 0.4, 1), ("plant", 0.3, 1), ("tv_monitor", 0.3, 1),
        ("clothes", 0.3, 1),
    ),
}
ROOM_TYPES = tuple(ROOM_PRIORS)
EXTRA_ROOM_TYPES = ("bedroom", "office", "gym", "bathroom", "bedroom")
FLOOR_TEXTURES = {"bedroom": "carpet", "bathroom": "tile", "kitchen": "tile", "living_room": "wood",
                  "office": "wood", "gym": "carpet"}


@dataclass(frozen=True)
class HouseConfig:
    """Size of generated houses; presets choose one."""

    min_rooms: int = 4
    max_rooms: int = 6
    width_m: tuple[float, float] = (9.0, 13.0)
    depth_m: tuple[float, float] = (7.0, 10.0)
    min_room_m: float = 2.8
    wall_height_m: float = 2.6
    wall_thickness_m: float = 0.1
    door_width_m: float = 1.0
    extra_door_p: float = 0.3
    object_gap_m: float = 0.08
    door_clearance_m: float = 1.1


def _split_rooms(rng: np.random.Generator, w: float, d: float, n: int, min_side: float) -> list[list[float]]:
    rooms = [[0.0, 0.0, w, d]]
    for _ in range(100):
        if len(rooms) >= n:
            break
        rooms.sort(key=lambda r: -(r[2] - r[0]) * (r[3] - r[1]))
        for i, (x0, y0, x1, y1) in enumerate(rooms):
            horizontal_cut = (y1 - y0) > (x1 - x0)
            lo, hi = (y0, y1) if horizontal_cut else (x0, x1)
            if hi - lo < 2 * min_side:
                continue
            cut = round(float(rng.uniform(max(lo + min_side, lo + 0.35 * (hi - lo)),
                                          min(hi - min_side, lo + 0.65 * (hi - lo)))), 2)
            a, b = ([x0, y0, x1, cut], [x0, cut, x1, y1]) if horizontal_cut else ([x0, y0, cut, y1], [cut, y0, x1, y1])
            rooms[i:i + 1] = [a, b]
            break
        else:
            break
    return rooms


def _shared_edge(a: Room, b: Room) -> tuple[bool, float, float, float] | None:
    """(horizontal, fixed coordinate, start, end) of the wall two rooms share, if long enough for a door."""
    eps = 1e-6
    sides = ((a.y1, b.y0, True), (a.y0, b.y1, True), (a.x1, b.x0, False), (a.x0, b.x1, False))
    for fixed_a, fixed_b, horizontal in sides:
        if abs(fixed_a - fixed_b) > eps:
            continue
        lo, hi = (max(a.x0, b.x0), min(a.x1, b.x1)) if horizontal else (max(a.y0, b.y0), min(a.y1, b.y1))
        if hi - lo >= 1.6:
            return horizontal, fixed_a, lo, hi
    return None


def _assign_types(rng: np.random.Generator, rooms: list[list[float]]) -> list[str]:
    order = sorted(range(len(rooms)), key=lambda i: -(rooms[i][2] - rooms[i][0]) * (rooms[i][3] - rooms[i][1]))
    types = [""] * len(rooms)
    base = ["living_room", "bedroom", "kitchen"]
    extras = list(EXTRA_ROOM_TYPES)
    rng.shuffle(extras)
    for rank, i in enumerate(order[:-1]):
        types[i] = base[rank] if rank < len(base) else extras[(rank - len(base)) % len(extras)]
    types[order[-1]] = "bathroom"
    return types


def _walls_with_doors(rooms: list[Room], doors: list[Door], cfg: HouseConfig) -> list[Wall]:
    lines: dict[tuple[bool, float], list[tuple[float, float]]] = {}
    for r in rooms:
        for horizontal, fixed, lo, hi in ((True, r.y0, r.x0, r.x1), (True, r.y1, r.x0, r.x1),
                                          (False, r.x0, r.y0, r.y1), (False, r.x1, r.y0, r.y1)):
            lines.setdefault((horizontal, round(fixed, 4)), []).append((lo, hi))
    walls = []
    t = cfg.wall_thickness_m
    for (horizontal, fixed), spans in sorted(lines.items()):
        spans.sort()
        merged = [list(spans[0])]
        for lo, hi in spans[1:]:
            if lo <= merged[-1][1] + 1e-6:
                merged[-1][1] = max(merged[-1][1], hi)
            else:
                merged.append([lo, hi])
        gaps = sorted(
            ((d.x if horizontal else d.y) - d.width / 2, (d.x if horizontal else d.y) + d.width / 2)
            for d in doors if d.horizontal == horizontal and abs((d.y if horizontal else d.x) - fixed) < 1e-4
        )
        for lo, hi in merged:
            pieces, start = [], lo - t / 2
            for g0, g1 in gaps:
                if g0 >= lo and g1 <= hi:
                    pieces.append((start, g0))
                    start = g1
            pieces.append((start, hi + t / 2))
            for a, b in pieces:
                if b - a < 1e-3:
                    continue
                if horizontal:
                    walls.append(Wall(a, fixed, b, fixed, t, cfg.wall_height_m))
                else:
                    walls.append(Wall(fixed, a, fixed, b, t, cfg.wall_height_m))
    return walls


def footprint_polygon(x: float, y: float, yaw: float, w: float, d: float) -> Polygon:
    c, s = math.cos(yaw), math.sin(yaw)
    pts = [(x + c * px - s * py, y + s * px + c * py) for px, py in ((-w / 2, -d / 2), (w / 2, -d / 2),
                                                                     (w / 2, d / 2), (-w / 2, d / 2))]
    return Polygon(pts)


def _door_zones(doors: list[Door], cfg: HouseConfig) -> list[Polygon]:
    zones = []
    for door in doors:
        half_w, reach = door.width / 2 + 0.15, cfg.door_clearance_m
        if door.horizontal:
            zones.append(box(door.x - half_w, door.y - reach, door.x + half_w, door.y + reach))
        else:
            zones.append(box(door.x - reach, door.y - half_w, door.x + reach, door.y + half_w))
    return zones


def _place_objects(rng: np.random.Generator, rooms: list[Room], doors: list[Door], cfg: HouseConfig,
                   library: AssetLibrary, instance_split: str) -> list[ObjectSpec]:
    objects: list[ObjectSpec] = []
    placed: list[Polygon] = list(_door_zones(doors, cfg))
    gap = cfg.object_gap_m
    inner = cfg.wall_thickness_m / 2 + 0.01
    for room in rooms:
        room_poly = prep(box(room.x0 + inner, room.y0 + inner, room.x1 - inner, room.y1 - inner))
        for category, p, max_count in ROOM_PRIORS[room.room_type]:
            count = sum(rng.random() < p for _ in range(max_count))
            models = library.models(category, instance_split)
            if not models:
                continue
            for _ in range(count):
                info = models[int(rng.integers(len(models)))]
                w, d, h = info.size
                for _attempt in range(40):
                    if info.against_wall:
                        side = int(rng.integers(4))
                        yaw = (0.0, math.pi / 2, math.pi, -math.pi / 2)[side]  # back (+Y) faces the wall
                        if side in (0, 2):
                            span = (room.x0 + inner + w / 2, room.x1 - inner - w / 2)
                            yy = room.y1 - inner - d / 2 if side == 0 else room.y0 + inner + d / 2
                            if span[0] > span[1]:
                                continue
                            x, y = float(rng.uniform(*span)), yy
                        else:
                            span = (room.y0 + inner + w / 2, room.y1 - inner - w / 2)
                            xx = room.x0 + inner + d / 2 if side == 1 else room.x1 - inner - d / 2
                            if span[0] > span[1]:
                                continue
                            x, y = xx, float(rng.uniform(*span))
                    else:
                        yaw = float(rng.integers(4)) * math.pi / 2
                        if category == "chair":
                            yaw += float(rng.uniform(-0.4, 0.4))
                        margin = max(w, d) / 2 + 0.3
                        if room.x1 - room.x0 < 2 * margin or room.y1 - room.y0 < 2 * margin:
                            break
                        x = float(rng.uniform(room.x0 + margin, room.x1 - margin))
                        y = float(rng.uniform(room.y0 + margin, room.y1 - margin))
                    poly = footprint_polygon(x, y, yaw, w, d)
                    if not room_poly.contains(poly):
                        continue
                    grown = poly.buffer(gap)
                    if category == "distractor:rug":  # rugs lie under furniture
                        grown = poly.buffer(-0.3) if poly.area > 1 else poly
                    if any(grown.intersects(q) for q in placed):
                        continue
                    # keep free floor around non-wall objects so they do not wall off a room
                    if not info.against_wall and category != "distractor:rug":
                        placed.append(poly.buffer(0.45))
                    else:
                        placed.append(poly)
                    objects.append(ObjectSpec(
                        object_id=len(objects), category=category, model_id=info.model_id, room_id=room.room_id,
                        x=round(x, 4), y=round(y, 4), z=round(info.elevation, 4), yaw=round(yaw, 6), size=(w, d, h),
                    ))
                    break
    return objects


def generate_house(seed: int, config: HouseConfig | None = None, library: str = "procedural") -> SceneSpec:
    """The house of `seed`: deterministic, every goal object reachable, no overlaps."""
    from ..geodesic import remove_unreachable_objects

    cfg = config or HouseConfig()
    lib = get_library(library)
    instance_split = "eval" if house_range_of(seed) in UNSEEN_MODEL_RANGES else "train"
    rng = np.random.default_rng([RNG_STREAM, seed])
    width = round(float(rng.uniform(*cfg.width_m)), 2)
    depth = round(float(rng.uniform(*cfg.depth_m)), 2)
    n_rooms = int(rng.integers(cfg.min_rooms, cfg.max_rooms + 1))
    boxes = _split_rooms(rng, width, depth, n_rooms, cfg.min_room_m)
    types = _assign_types(rng, boxes)
    rooms = [
        Room(i, t, *map(float, b), floor_texture=FLOOR_TEXTURES[t],
             wall_texture="tile" if t == "bathroom" else "plaster")
        for i, (t, b) in enumerate(zip(types, boxes, strict=True))
    ]
    edges = [(i, j, e) for i in range(len(rooms)) for j in range(i + 1, len(rooms))
             if (e := _shared_edge(rooms[i], rooms[j])) is not None]
    order = rng.permutation(len(edges))
    parent = list(range(len(rooms)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    doors = []
    for k in order:
        i, j, (horizontal, fixed, lo, hi) = edges[k]
        joined = find(i) != find(j)
        if joined or rng.random() < cfg.extra_door_p:
            parent[find(i)] = find(j)
            pos = round(float(rng.uniform(lo + 0.3 + cfg.door_width_m / 2, hi - 0.3 - cfg.door_width_m / 2)), 3)
            x, y = (pos, fixed) if horizontal else (fixed, pos)
            doors.append(Door(x, y, cfg.door_width_m, horizontal, (i, j)))
    walls = _walls_with_doors(rooms, doors, cfg)
    objects = _place_objects(rng, rooms, doors, cfg, lib, instance_split)
    lights = [Light(r.center[0], r.center[1], cfg.wall_height_m - 0.2, (1.0, 0.95, 0.85)) for r in rooms]
    spec = SceneSpec(seed=seed, width=width, depth=depth, wall_height=cfg.wall_height_m, rooms=rooms, walls=walls,
                     doors=doors, objects=objects, lights=lights, library=library, generator_version=GENERATOR_VERSION)
    return remove_unreachable_objects(spec)

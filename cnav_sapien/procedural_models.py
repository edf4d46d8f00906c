"""Procedural furniture built from trimesh primitives: recognisable per category, cheap to render.

Why: every benchmark category must exist on any machine (the Sweet Home 3D package may be absent, and
some categories have no or few real models: cushion, picture, counter, seating). Each category has a few
variants (proportions and colours); variants are split into train and eval instances so evaluation houses
hold objects never seen in training. Models follow the canonical frame of `cnav_sapien.assets`.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cache
from pathlib import Path

import numpy as np
import trimesh

from .assets import AssetError, ModelInfo, cache_root
from .constants import CATEGORIES
from .fileio import atomic_write_bytes

CACHE_VERSION = 1
Part = tuple[trimesh.Trimesh, tuple[int, int, int]]
Builder = Callable[[np.random.Generator], list[Part]]

WOOD = ((122, 84, 50), (160, 118, 74), (92, 62, 40), (190, 160, 120))
FABRIC = ((70, 90, 140), (150, 60, 60), (90, 120, 80), (200, 190, 170), (60, 60, 70))
WHITE = (235, 235, 232)
METAL = (150, 150, 155)
DARK = (30, 30, 34)


def box(size: tuple[float, float, float], center: tuple[float, float, float]) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=size, transform=trimesh.transformations.translation_matrix(center))


def cyl(radius: float, height: float, center: tuple[float, float, float], sections: int = 12) -> trimesh.Trimesh:
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    m.apply_translation(center)
    return m


def sphere(radius: float, center: tuple[float, float, float]) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=1, radius=radius)
    m.apply_translation(center)
    return m


def pick(rng: np.random.Generator, options: tuple) -> tuple:
    return options[int(rng.integers(len(options)))]


def legs(w: float, d: float, h: float, t: float, color: tuple) -> list[Part]:
    xs, ys = (w / 2 - t / 2, -w / 2 + t / 2), (d / 2 - t / 2, -d / 2 + t / 2)
    return [(box((t, t, h), (x, y, h / 2)), color) for x in xs for y in ys]


def bed(rng):
    w, d = rng.uniform(1.0, 1.7), rng.uniform(1.9, 2.1)
    frame, sheet = pick(rng, WOOD), pick(rng, FABRIC)
    return [
        (box((w, d, 0.3), (0, 0, 0.15)), frame),
        (box((w - 0.06, d - 0.1, 0.22), (0, 0.02, 0.41)), WHITE),
        (box((w - 0.04, d * 0.6, 0.05), (0, -d * 0.18, 0.54)), sheet),
        (box((w, 0.08, 0.9), (0, d / 2 - 0.04, 0.45)), frame),
        (box((w * 0.35, 0.35, 0.1), (-w * 0.22, d / 2 - 0.3, 0.57)), WHITE),
        (box((w * 0.35, 0.35, 0.1), (w * 0.22, d / 2 - 0.3, 0.57)), WHITE),
    ]


def cabinet(rng):
    w, d, h = rng.uniform(0.6, 1.2), rng.uniform(0.35, 0.55), rng.uniform(1.2, 2.0)
    c = pick(rng, WOOD)
    parts = [(box((w, d, h), (0, 0, h / 2)), c)]
    parts += [(box((0.02, 0.02, 0.15), (sx * 0.06, -d / 2 - 0.01, h * 0.5)), METAL) for sx in (-1, 1)]
    parts.append((box((0.01, 0.005, h * 0.95), (0, -d / 2 - 0.003, h / 2)), DARK))
    return parts


def chair(rng):
    s, h_seat, c = rng.uniform(0.42, 0.5), rng.uniform(0.42, 0.48), pick(rng, WOOD)
    cushion = pick(rng, FABRIC)
    return legs(s, s, h_seat, 0.04, c) + [
        (box((s, s, 0.05), (0, 0, h_seat + 0.025)), cushion),
        (box((s, 0.04, 0.45), (0, s / 2 - 0.02, h_seat + 0.27)), c),
    ]


def chest_of_drawers(rng):
    w, d, h = rng.uniform(0.7, 1.2), rng.uniform(0.4, 0.5), rng.uniform(0.7, 1.1)
    c = pick(rng, WOOD)
    parts = [(box((w, d, h), (0, 0, h / 2)), c)]
    n = 3 + int(rng.integers(2))
    for i in range(n):
        z = h * (i + 0.5) / n
        parts.append((box((w * 0.9, 0.01, h / n * 0.8), (0, -d / 2 - 0.005, z)), pick(rng, WOOD)))
        parts.append((box((0.12, 0.03, 0.02), (0, -d / 2 - 0.02, z)), METAL))
    return parts


def cushion(rng):
    s = rng.uniform(0.4, 0.55)
    return [(box((s, s, 0.15), (0, 0, 0.075)), pick(rng, FABRIC)), (sphere(0.05, (0, 0, 0.15)), pick(rng, FABRIC))]


def picture(rng):
    w, h = rng.uniform(0.5, 1.0), rng.uniform(0.4, 0.7)
    z0 = 1.2
    art = tuple(int(v) for v in rng.integers(40, 220, 3))
    return [
        (box((w, 0.04, h), (0, 0, z0 + h / 2)), pick(rng, WOOD)),
        (box((w * 0.85, 0.01, h * 0.8), (0, -0.025, z0 + h / 2)), art),
        (box((w * 0.3, 0.012, h * 0.3), (w * 0.15, -0.03, z0 + h * 0.45)), pick(rng, FABRIC)),
    ]


def plant(rng):
    h = rng.uniform(0.7, 1.4)
    pot = pick(rng, ((180, 90, 60), (200, 200, 200), (60, 60, 60)))
    green = pick(rng, ((40, 120, 40), (60, 140, 50), (30, 100, 60)))
    parts = [(cyl(0.17, 0.3, (0, 0, 0.15)), pot), (cyl(0.02, h * 0.5, (0, 0, 0.3 + h * 0.25), 6), (90, 70, 40))]
    for i in range(4):
        a = i * np.pi / 2 + rng.uniform(0, 0.5)
        r = rng.uniform(0.08, 0.15)
        centre = (r * np.cos(a), r * np.sin(a), 0.3 + h * rng.uniform(0.5, 0.8))
        parts.append((sphere(rng.uniform(0.15, 0.22), centre), green))
    parts.append((sphere(0.2, (0, 0, 0.3 + h * 0.85)), green))
    return parts


def sink(rng):
    w, c = rng.uniform(0.5, 0.8), pick(rng, WOOD)
    return [
        (box((w, 0.45, 0.8), (0, 0, 0.4)), c),
        (box((w, 0.48, 0.06), (0, 0, 0.83)), WHITE),
        (box((w * 0.6, 0.3, 0.02), (0, -0.02, 0.87)), (200, 210, 220)),
        (cyl(0.015, 0.2, (0, 0.18, 0.96), 6), METAL),
    ]


def sofa(rng):
    w, d, c = rng.uniform(1.6, 2.3), rng.uniform(0.8, 0.95), pick(rng, FABRIC)
    return [
        (box((w, d, 0.42), (0, 0, 0.21)), c),
        (box((w, 0.2, 0.45), (0, d / 2 - 0.1, 0.62)), c),
        (box((0.18, d, 0.25), (-w / 2 + 0.09, 0, 0.54)), c),
        (box((0.18, d, 0.25), (w / 2 - 0.09, 0, 0.54)), c),
        (box((w / 2 - 0.2, d - 0.25, 0.1), (-w / 4 + 0.05, -0.1, 0.47)), tuple(min(255, v + 30) for v in c)),
        (box((w / 2 - 0.2, d - 0.25, 0.1), (w / 4 - 0.05, -0.1, 0.47)), tuple(min(255, v + 30) for v in c)),
    ]


def stool(rng):
    r, h = rng.uniform(0.16, 0.22), rng.uniform(0.45, 0.75)
    c = pick(rng, WOOD)
    parts = [(cyl(r, 0.05, (0, 0, h)), pick(rng, FABRIC))]
    parts += [(cyl(0.02, h, (r * 0.7 * np.cos(a), r * 0.7 * np.sin(a), h / 2), 6), c) for a in np.arange(3) * 2.1]
    return parts


def table(rng):
    w, d, h = rng.uniform(0.9, 1.8), rng.uniform(0.7, 1.0), rng.uniform(0.72, 0.78)
    c = pick(rng, WOOD)
    return legs(w, d, h - 0.04, 0.06, c) + [(box((w, d, 0.04), (0, 0, h - 0.02)), c)]


def toilet(rng):
    return [
        (box((0.38, 0.5, 0.4), (0, -0.05, 0.2)), WHITE),
        (cyl(0.2, 0.05, (0, -0.1, 0.42)), (220, 220, 225)),
        (box((0.42, 0.18, 0.4), (0, 0.26, 0.6)), WHITE),
        (box((0.06, 0.02, 0.02), (0.1, 0.16, 0.75)), METAL),
    ]


def shower(rng):
    s = rng.uniform(0.8, 1.0)
    glass = (170, 200, 215)
    return [
        (box((s, s, 0.08), (0, 0, 0.04)), WHITE),
        (box((s, 0.02, 2.0), (0, -s / 2, 1.0)), glass),
        (box((0.02, s, 2.0), (-s / 2, 0, 1.0)), glass),
        (box((0.02, s, 2.0), (s / 2, 0, 1.0)), glass),
        (cyl(0.015, 1.2, (0, s / 2 - 0.05, 1.3), 6), METAL),
        (cyl(0.09, 0.03, (0, s / 2 - 0.15, 1.95)), METAL),
    ]


def towel(rng):
    c = pick(rng, FABRIC)
    return [
        (box((0.7, 0.06, 0.04), (0, 0.03, 1.25)), METAL),
        (box((0.55, 0.03, 0.7), (0, -0.01, 0.9)), c),
        (box((0.05, 0.1, 1.25), (-0.33, 0.03, 0.625)), METAL),
        (box((0.05, 0.1, 1.25), (0.33, 0.03, 0.625)), METAL),
    ]


def tv_monitor(rng):
    w = rng.uniform(0.9, 1.4)
    c = pick(rng, WOOD)
    return [
        (box((w + 0.3, 0.45, 0.5), (0, 0, 0.25)), c),
        (box((0.2, 0.12, 0.1), (0, 0.05, 0.55)), DARK),
        (box((w, 0.06, w * 0.58), (0, 0.05, 0.6 + w * 0.29)), DARK),
        (box((w * 0.94, 0.01, w * 0.52), (0, 0.015, 0.6 + w * 0.29)), (40, 60, 110)),
    ]


def bathtub(rng):
    w = rng.uniform(1.5, 1.8)
    return [
        (box((w, 0.75, 0.55), (0, 0, 0.275)), WHITE),
        (box((w - 0.15, 0.6, 0.02), (0, 0, 0.56)), (180, 205, 225)),
        (cyl(0.02, 0.2, (w / 2 - 0.1, 0.3, 0.65), 6), METAL),
    ]


def counter(rng):
    w = rng.uniform(1.4, 2.4)
    top = pick(rng, ((60, 60, 60), (220, 215, 205), (120, 110, 100)))
    c = pick(rng, WOOD)
    parts = [(box((w, 0.62, 0.88), (0, 0, 0.44)), c), (box((w + 0.04, 0.66, 0.04), (0, 0, 0.9)), top)]
    parts += [(box((0.1, 0.03, 0.02), (x, -0.33, 0.75)), METAL) for x in np.linspace(-w / 2 + 0.3, w / 2 - 0.3, 3)]
    return parts


def fireplace(rng):
    w = rng.uniform(1.2, 1.6)
    brick = pick(rng, ((150, 70, 55), (170, 160, 150), (110, 100, 95)))
    return [
        (box((w, 0.45, 1.1), (0, 0, 0.55)), brick),
        (box((w * 0.55, 0.05, 0.6), (0, -0.21, 0.35)), DARK),
        (box((w + 0.15, 0.5, 0.08), (0, 0, 1.14)), pick(rng, WOOD)),
        (sphere(0.1, (0, -0.1, 0.15)), (230, 120, 30)),
    ]


def clothes(rng):
    w = rng.uniform(0.8, 1.2)
    parts = [
        (box((w, 0.04, 0.04), (0, 0, 1.6)), METAL),
        (box((0.04, 0.4, 0.04), (-w / 2, 0, 0.02)), METAL),
        (box((0.04, 0.4, 0.04), (w / 2, 0, 0.02)), METAL),
        (box((0.03, 0.03, 1.6), (-w / 2, 0, 0.8)), METAL),
        (box((0.03, 0.03, 1.6), (w / 2, 0, 0.8)), METAL),
    ]
    for x in np.linspace(-w / 2 + 0.15, w / 2 - 0.15, 4):
        parts.append((box((0.12, 0.4, rng.uniform(0.6, 0.9)), (x, 0, 1.55 - 0.4)), pick(rng, FABRIC)))
    return parts


def gym_equipment(rng):
    frame = pick(rng, (DARK, (60, 60, 80), (120, 30, 30)))
    return [
        (box((0.75, 1.7, 0.18), (0, 0, 0.09)), frame),
        (box((0.55, 1.4, 0.03), (0, 0.05, 0.2)), (50, 50, 50)),
        (box((0.05, 0.05, 1.1), (-0.35, -0.75, 0.7)), METAL),
        (box((0.05, 0.05, 1.1), (0.35, -0.75, 0.7)), METAL),
        (box((0.75, 0.25, 0.08), (0, -0.78, 1.25)), frame),
    ]


def seating(rng):
    w = rng.uniform(1.2, 1.8)
    c, cu = pick(rng, WOOD), pick(rng, FABRIC)
    return legs(w, 0.4, 0.42, 0.05, c) + [
        (box((w, 0.42, 0.06), (0, 0, 0.45)), cu),
        (box((w, 0.05, 0.4), (0, 0.19, 0.7)), c),
    ]


def lamp(rng):
    return [(cyl(0.15, 0.03, (0, 0, 0.015)), DARK), (cyl(0.015, 1.4, (0, 0, 0.72), 6), METAL),
            (cyl(0.2, 0.3, (0, 0, 1.5)), (240, 225, 190))]


def shelf(rng):
    w, c = rng.uniform(0.8, 1.2), pick(rng, WOOD)
    parts = [(box((0.03, 0.3, 1.8), (x, 0, 0.9)), c) for x in (-w / 2, w / 2)]
    parts += [(box((w, 0.3, 0.03), (0, 0, z)), c) for z in (0.05, 0.5, 0.95, 1.4, 1.78)]
    parts += [(box((w * 0.25, 0.2, 0.3), (rng.uniform(-w / 3, w / 3), 0, z + 0.17)), pick(rng, FABRIC))
              for z in (0.5, 0.95)]
    return parts


def rug(rng):
    return [(box((rng.uniform(1.4, 2.2), rng.uniform(1.0, 1.6), 0.015), (0, 0, 0.0075)), pick(rng, FABRIC))]


def fridge(rng):
    return [(box((0.7, 0.7, 1.8), (0, 0, 0.9)), WHITE), (box((0.03, 0.04, 0.5), (0.28, -0.37, 1.2)), METAL)]


BUILDERS: dict[str, Builder] = {
    "bed": bed, "cabinet": cabinet, "chair": chair, "chest_of_drawers": chest_of_drawers, "cushion": cushion,
    "picture": picture, "plant": plant, "sink": sink, "sofa": sofa, "stool": stool, "table": table,
    "toilet": toilet, "shower": shower, "towel": towel, "tv_monitor": tv_monitor, "bathtub": bathtub,
    "counter": counter, "fireplace": fireplace, "clothes": clothes, "gym_equipment": gym_equipment,
    "seating": seating, "distractor:lamp": lamp, "distractor:shelf": shelf, "distractor:rug": rug,
    "distractor:fridge": fridge,
}
AGAINST_WALL = {
    "bed", "cabinet", "chest_of_drawers", "picture", "sink", "sofa", "toilet", "shower", "towel", "tv_monitor",
    "bathtub", "counter", "fireplace", "distractor:shelf", "distractor:fridge",
}
VARIANTS = 4  # variants 0-2 are train instances, 3 is the unseen eval instance
EVAL_VARIANTS = (3,)
assert set(CATEGORIES) <= set(BUILDERS)


def model_id_for(category: str, variant: int) -> str:
    return f"proc/{category}/{variant}"


@cache
def build_parts(model_id: str) -> tuple[Part, ...]:
    try:
        _, category, variant_s = model_id.split("/")
        builder, variant = BUILDERS[category], int(variant_s)
    except (ValueError, KeyError):
        raise AssetError(f"unknown procedural model {model_id!r}") from None
    rng = np.random.default_rng([CACHE_VERSION, sum(map(ord, category)) * 1000 + variant])
    parts = builder(rng)
    lo = np.min([p.bounds[0] for p, _ in parts], axis=0)
    hi = np.max([p.bounds[1] for p, _ in parts], axis=0)
    shift = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    if category == "picture":  # pictures hang on walls: keep their height above the floor
        shift[2] = 0.0
    out = []
    for mesh, color in parts:
        m = mesh.copy()
        m.apply_translation(shift)
        out.append((m, color))
    return tuple(out)


@cache
def model_info(model_id: str) -> ModelInfo:
    """What houses need to know about procedural model `model_id` (cached: models never change)."""
    parts = build_parts(model_id)
    category, variant = model_id.split("/")[1], int(model_id.split("/")[2])
    mesh = trimesh.util.concatenate([p for p, _ in parts])
    ext = mesh.bounds[1] - mesh.bounds[0]
    return ModelInfo(
        model_id=model_id, category=category, size=(float(ext[0]), float(ext[1]), float(mesh.bounds[1][2])),
        source="procedural", instance_split="eval" if variant in EVAL_VARIANTS else "train",
        faces=len(mesh.faces), against_wall=category in AGAINST_WALL,
    )


class ProceduralLibrary:
    """Procedural models for all 21 categories plus a few distractors, exported to GLB once per machine."""

    name = "procedural"

    def __init__(self, cache_dir: Path | None = None):
        self.cache_dir = (cache_dir or cache_root()) / f"procedural_v{CACHE_VERSION}"

    def models(self, category: str, instance_split: str) -> list[ModelInfo]:
        if category not in BUILDERS:
            raise AssetError(f"unknown category {category!r} (expected one of: {', '.join(BUILDERS)})")
        if instance_split not in ("train", "eval"):
            raise AssetError(f"unknown instance split {instance_split!r} (expected one of: train, eval)")
        variants = [v for v in range(VARIANTS) if (v in EVAL_VARIANTS) == (instance_split == "eval")]
        return [self.info(model_id_for(category, v)) for v in variants]

    def info(self, model_id: str) -> ModelInfo:
        return model_info(model_id)

    def mesh(self, model_id: str) -> trimesh.Trimesh:
        return trimesh.util.concatenate([p for p, _ in build_parts(model_id)])

    def visual_path(self, model_id: str) -> Path:
        path = self.cache_dir / (model_id.replace("/", "__").replace(":", "_") + ".glb")
        if not path.exists():
            scene = trimesh.Scene()
            for i, (mesh, color) in enumerate(build_parts(model_id)):
                m = mesh.copy()
                m.visual = trimesh.visual.TextureVisuals(
                    material=trimesh.visual.material.PBRMaterial(
                        baseColorFactor=[*color, 255], metallicFactor=0.0, roughnessFactor=0.8
                    )
                )
                scene.add_geometry(m, node_name=f"part{i}")
            atomic_write_bytes(path, scene.export(file_type="glb"))
        return path

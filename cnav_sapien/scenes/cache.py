"""Houses and their geodesic maps, generated once per process (and per seed, config, library)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from ..geodesic import GeodesicMap, build_occupancy
from .generator import HouseConfig, generate_house
from .spec import SceneSpec


@dataclass
class House:
    spec: SceneSpec
    geo: GeodesicMap


@lru_cache(maxsize=64)
def load_house(seed: int, config: HouseConfig, library: str = "procedural", scene_dir: str | None = None) -> House:
    """The house of `seed`: read from `<scene_dir>/house_<seed>.json` when that file exists, else generated."""
    path = Path(scene_dir) / f"house_{seed}.json" if scene_dir else None
    spec = SceneSpec.load(path) if path is not None and path.exists() else generate_house(seed, config, library)
    return House(spec, GeodesicMap(build_occupancy(spec)))

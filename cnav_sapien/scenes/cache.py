"""Houses and their geodesic maps, generated once per process (and per seed, config, library)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

from ..geodesic import GeodesicMap, build_occupancy
from .generator import HouseConfig, generate_house
from .spec import SceneSpec


@dataclass
class House:
    spec: SceneSpec
    geo: GeodesicMap


@lru_cache(maxsize=64)
def load_house(seed: int, config: HouseConfig, library: str = "procedural") -> House:
    spec = generate_house(seed, config, library)
    return House(spec, GeodesicMap(build_occupancy(spec)))

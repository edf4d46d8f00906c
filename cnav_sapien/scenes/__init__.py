"""Procedural houses: `SceneSpec` records and the seeded generator."""

from .generator import HouseConfig, generate_house
from .spec import SceneSpec, SceneSpecError

__all__ = ["HouseConfig", "SceneSpec", "SceneSpecError", "generate_house"]

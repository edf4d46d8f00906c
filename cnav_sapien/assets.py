"""Object model libraries: the interface houses and the renderer use, and the registry that picks one.

A *model* is a piece of furniture in a canonical frame: Z up, metres, its footprint centred on the origin,
its bottom at z = 0, its front facing -Y (Sweet Home 3D's +Z front after the Y-up -> Z-up rotation).
Houses place models by id; the renderer loads `visual_path(model_id)` (a GLB with materials) and the
occupancy grid rasterises `mesh(model_id)`. Two libraries implement the interface:

- `ProceduralLibrary` (`cnav_sapien/procedural_models.py`): trimesh-built models for all 21 categories and
  some distractors; always available, used for categories with too few real models and as the fallback.
- the Sweet Home 3D library (issue 3), converted once per machine into `data/cache/assets/`.

Why per-category train / eval instance sets: evaluation houses must hold object instances never seen in
training, as the paper's unseen scenes do.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol

import trimesh

INSTANCE_SPLITS = ("train", "eval")


def repo_root() -> Path:
    return Path(__file__).resolve().parent.parent


def data_root() -> Path:
    """Where data and caches go (git-ignored); `CNAV_DATA` overrides `<repo>/data`."""
    return Path(os.environ.get("CNAV_DATA", repo_root() / "data"))


def cache_root() -> Path:
    """Converted models and textures; `CNAV_CACHE` overrides `<data>/cache/assets` (tests share the real one)."""
    return Path(os.environ.get("CNAV_CACHE", data_root() / "cache" / "assets"))


class AssetError(ValueError):
    """A missing or broken model, or a manifest entry that points nowhere."""


@dataclass(frozen=True)
class ModelInfo:
    """What houses need to know about a model without loading it."""

    model_id: str
    category: str  # a benchmark category, or "distractor:<kind>"
    size: tuple[float, float, float]  # width (x), depth (y), height (z) in metres
    source: str  # "procedural" or "sh3d"
    instance_split: str  # "train", "eval" or "both"
    license: str = "CC0"
    creator: str = "cnav-sapien"
    faces: int = 0
    against_wall: bool = False  # placed with its back to a wall (beds, cabinets, toilets, tvs ...)
    elevation: float = 0.0  # height (m) of the model's bottom when placed (wall-mounted pieces)

    def to_json(self) -> dict:
        return asdict(self)


class AssetLibrary(Protocol):
    """What a model library provides. Implementations must be deterministic."""

    name: str

    def models(self, category: str, instance_split: str) -> list[ModelInfo]:
        """Models of `category` usable in houses of `instance_split` ("train" or "eval"), sorted by id."""
        ...

    def info(self, model_id: str) -> ModelInfo: ...

    def mesh(self, model_id: str) -> trimesh.Trimesh:
        """Collision/occupancy mesh in the canonical frame (one Trimesh)."""
        ...

    def visual_path(self, model_id: str) -> Path:
        """A GLB file of the visual model in the canonical frame (materials included)."""
        ...


def stable_hash(*parts: object) -> str:
    h = hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


class CombinedLibrary:
    """Prefers a primary library per category; falls back to a secondary one where it has no models."""

    def __init__(self, primary: AssetLibrary, fallback: AssetLibrary, *, min_models: int = 2):
        self.primary, self.fallback, self.min_models = primary, fallback, min_models
        self.name = f"{primary.name}+{fallback.name}"

    def _owner(self, model_id: str) -> AssetLibrary:
        return self.fallback if model_id.startswith("proc/") else self.primary

    def models(self, category: str, instance_split: str) -> list[ModelInfo]:
        found = self.primary.models(category, instance_split)
        if len(found) >= self.min_models or (found and instance_split == "eval"):
            return found
        return found + self.fallback.models(category, instance_split)

    def info(self, model_id: str) -> ModelInfo:
        return self._owner(model_id).info(model_id)

    def mesh(self, model_id: str) -> trimesh.Trimesh:
        return self._owner(model_id).mesh(model_id)

    def visual_path(self, model_id: str) -> Path:
        return self._owner(model_id).visual_path(model_id)

"""The model libraries by name: "procedural" (generated meshes) and "sh3d" (Sweet Home 3D furniture with the
procedural models as fallback), built once per process.

Why a module of its own: the libraries implement `assets.AssetLibrary` and import `assets`; the factory that
picks one imports them, so it cannot live in `assets` without an import circle.
"""

from __future__ import annotations

from .assets import AssetError, AssetLibrary, CombinedLibrary
from .procedural_models import ProceduralLibrary
from .sh3d.library import load_sh3d_library

_LIBRARIES: dict[str, AssetLibrary] = {}
LIBRARY_NAMES = ("procedural", "sh3d")


def get_library(name: str = "procedural") -> AssetLibrary:
    """The model library called `name` ("procedural", or "sh3d": real furniture with procedural fallback)."""
    if name not in LIBRARY_NAMES:
        raise AssetError(f"unknown asset library {name!r} (expected one of: {', '.join(LIBRARY_NAMES)})")
    if name not in _LIBRARIES:
        procedural = ProceduralLibrary()
        if name == "procedural":
            _LIBRARIES[name] = procedural
        else:
            sh3d = load_sh3d_library()
            _LIBRARIES[name] = procedural if sh3d is None else CombinedLibrary(sh3d, procedural)
    return _LIBRARIES[name]

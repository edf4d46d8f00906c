"""Procedural floor and wall textures (wood, tile, carpet, plaster), generated, so free of any license.

Each (kind, variant) is a deterministic, seamlessly tileable 256 x 256 RGB image covering
`TEXTURE_SIZE_M[kind]` metres of surface; it is written once as a PNG into `data/cache/assets/textures/`.
`texture_material` wraps it in a SAPIEN `RenderMaterial`; `tiled_box_shape` builds a box render shape whose
UVs repeat the texture at its real-world size (SAPIEN's primitive boxes stretch a texture over each face).

Why generated: house floors and walls need variety so that a policy does not key on one floor colour,
and generated images need no credits and no download.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from PIL import Image
from scipy.ndimage import gaussian_filter

from .assets import AssetError, cache_root, stable_hash
from .fileio import atomic_write_bytes

TEXTURE_VERSION = 1  # bump when the generators change: the file names change with it
TEXTURE_PIXELS = 256
TEXTURE_SIZE_M: dict[str, float] = {"wood": 1.6, "tile": 1.2, "carpet": 1.0, "plaster": 2.0}
ROUGHNESS: dict[str, float] = {"wood": 0.55, "tile": 0.35, "carpet": 0.95, "plaster": 0.9}
PALETTES: dict[str, tuple[tuple[int, int, int], ...]] = {
    "wood": ((168, 122, 78), (104, 70, 46), (204, 172, 132), (150, 140, 128)),  # oak, walnut, ash, grey wash
    "tile": ((226, 226, 220), (212, 196, 170), (150, 155, 160), (178, 102, 72)),  # white, beige, grey, terracotta
    "carpet": ((122, 122, 128), (176, 160, 136), (82, 96, 132), (96, 116, 90)),  # grey, beige, blue, green
    "plaster": ((236, 233, 226), (231, 216, 191), (202, 211, 190), (201, 213, 226)),  # white, cream, sage, blue
}
TEXTURE_KINDS: tuple[str, ...] = tuple(PALETTES)


def num_variants(kind: str) -> int:
    return len(PALETTES[_check_kind(kind)])


def _check_kind(kind: str) -> str:
    if kind not in PALETTES:
        raise AssetError(f"unknown texture kind {kind!r} (expected one of: {', '.join(TEXTURE_KINDS)})")
    return kind


def _check(kind: str, variant: int) -> None:
    n = num_variants(kind)
    if not isinstance(variant, (int, np.integer)) or not 0 <= variant < n:
        raise AssetError(f"unknown {kind} texture variant {variant!r} (expected 0..{n - 1})")


def _noise(rng: np.random.Generator, shape: tuple[int, int], sigma: float | tuple[float, float]) -> np.ndarray:
    """Tileable smooth noise in [-1, 1] (white noise blurred with wrap-around borders)."""
    n = gaussian_filter(rng.standard_normal(shape), sigma, mode="wrap")
    return n / (np.abs(n).max() + 1e-9)


def texture_image(kind: str, variant: int) -> np.ndarray:
    """(256, 256, 3) uint8: the texture (rows = v from top, columns = u); deterministic, tileable."""
    _check(kind, variant)
    rng = np.random.default_rng(int(stable_hash("texture", kind, int(variant), TEXTURE_VERSION), 16))
    base = np.array(PALETTES[kind], dtype=np.float64)[variant] / 255.0
    shade = {"wood": _wood, "tile": _tile, "carpet": _carpet, "plaster": _plaster}[kind](rng, TEXTURE_PIXELS)
    rgb = np.clip(base[None, None, :] * shade[..., None], 0.0, 1.0)
    return np.round(rgb * 255).astype(np.uint8)


def _wood(rng: np.random.Generator, n: int) -> np.ndarray:
    """Planks along v: 8 across, per-plank tone, wavy grain, dark seams and staggered end joints."""
    planks = 8
    width = n // planks
    u = np.arange(n)[None, :].repeat(n, 0)
    v = np.arange(n)[:, None].repeat(n, 1)
    plank = u // width
    tone = 1.0 + 0.12 * rng.uniform(-1, 1, planks)[plank]
    warp = _noise(rng, (n, n), (12, 3))
    grain = 0.5 + 0.5 * np.sin(2 * np.pi * (u / 5.5 + 3.0 * warp + rng.uniform(0, 1, planks)[plank]))
    out = tone * (0.88 + 0.12 * grain) + 0.05 * _noise(rng, (n, n), 1.0)
    out[u % width == 0] *= 0.55
    joints = rng.integers(0, n, planks)
    out[(v == joints[plank]) | (v == (joints[plank] + n // 2) % n)] *= 0.6
    return out


def _tile(rng: np.random.Generator, n: int) -> np.ndarray:
    """4 x 4 square tiles (30 cm at 1.2 m) with grout lines and a slight tone per tile."""
    tiles = 4
    size = n // tiles
    u = np.arange(n)[None, :].repeat(n, 0)
    v = np.arange(n)[:, None].repeat(n, 1)
    index = (v // size) * tiles + u // size
    out = 1.0 + 0.05 * rng.uniform(-1, 1, tiles * tiles)[index] + 0.03 * _noise(rng, (n, n), 2.0)
    grout = (u % size < 2) | (v % size < 2)
    out[grout] = 0.7
    return out


def _carpet(rng: np.random.Generator, n: int) -> np.ndarray:
    """Fine fibres over a soft mottling."""
    return 1.0 + 0.10 * _noise(rng, (n, n), 0.7) + 0.06 * _noise(rng, (n, n), 10.0)


def _plaster(rng: np.random.Generator, n: int) -> np.ndarray:
    """Low-contrast mottled plaster."""
    return 0.97 + 0.03 * _noise(rng, (n, n), 6.0) + 0.015 * _noise(rng, (n, n), 1.0)


def texture_dir() -> Path:
    return cache_root() / "textures"


def texture_path(kind: str, variant: int) -> Path:
    """The PNG of texture (kind, variant), generated into the cache the first time."""
    _check(kind, variant)
    path = texture_dir() / f"{kind}-{int(variant)}-v{TEXTURE_VERSION}.png"
    if not path.is_file():
        buf = io.BytesIO()
        Image.fromarray(texture_image(kind, variant)).save(buf, format="PNG")
        atomic_write_bytes(path, buf.getvalue())
    return path


def texture_size_m(kind: str) -> float:
    """Metres of surface one repeat of a `kind` texture covers."""
    return TEXTURE_SIZE_M[_check_kind(kind)]


def texture_material(kind: str, variant: int):
    """A SAPIEN `RenderMaterial` whose base colour is texture (kind, variant).

    Examples:
        >>> mat = texture_material("wood", 2)  # doctest: +SKIP
        >>> builder.add_visual_from_file(floor_obj_with_uvs, material=mat)  # doctest: +SKIP
    """
    import sapien

    mat = sapien.render.RenderMaterial(base_color=[1.0, 1.0, 1.0, 1.0], roughness=ROUGHNESS[kind], metallic=0.0)
    mat.base_color_texture = sapien.render.RenderTexture2D(str(texture_path(kind, variant)))
    return mat


def tiled_box_mesh(
    half_size: tuple[float, float, float], kind: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A box centred on the origin as (vertices, triangles, normals, uvs), the UVs in units of the texture's
    real size, so a floor or wall of any size shows `kind` at its true scale."""
    size = texture_size_m(kind)
    h = np.asarray(half_size, dtype=np.float64)
    verts, tris, normals, uvs = [], [], [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            a, b = [(axis + 1) % 3, (axis + 2) % 3] if sign > 0 else [(axis + 2) % 3, (axis + 1) % 3]
            corners = []
            for ca, cb in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = np.zeros(3)
                p[axis], p[a], p[b] = sign * h[axis], ca * h[a], cb * h[b]
                corners.append(p)
            start = len(verts)
            verts += corners
            n = np.zeros(3)
            n[axis] = sign
            normals += [n] * 4
            uvs += [(p[a] / size, p[b] / size) for p in corners]
            tris += [(start, start + 1, start + 2), (start, start + 2, start + 3)]
    return (
        np.asarray(verts, dtype=np.float32), np.asarray(tris, dtype=np.uint32),
        np.asarray(normals, dtype=np.float32), np.asarray(uvs, dtype=np.float32),
    )


def tiled_box_shape(half_size: tuple[float, float, float], kind: str, variant: int):
    """A SAPIEN `RenderShapeTriangleMesh` of `tiled_box_mesh` with `texture_material(kind, variant)`;
    attach it to an entity's `sapien.render.RenderBodyComponent`."""
    import sapien

    vertices, triangles, normals, uvs = tiled_box_mesh(half_size, kind)
    return sapien.render.RenderShapeTriangleMesh(vertices, triangles, normals, uvs, texture_material(kind, variant))

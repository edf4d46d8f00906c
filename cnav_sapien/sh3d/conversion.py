"""Conversion of one catalog model into the canonical frame of `cnav_sapien.assets`: OBJ + MTL + textures
from the zip, rotated and stretched as Sweet Home 3D does, decimated to about `TARGET_FACES` faces, textures
baked into per-face-cluster colours (see the package docstring for the conventions).
"""

from __future__ import annotations

import io
import posixpath
import time
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from trimesh.resolvers import Resolver

from ..assets import (
    AssetError,
)
from .selection import ManifestEntry

TARGET_FACES = 3000  # per model after decimation (lavapipe renders ~6M triangles/s)
MIN_GROUP_FACES = 12  # a material keeps at least this many faces when decimated
TEXTURE_CLUSTERS = 4  # colours per textured material after baking


class _ZipResolver(Resolver):
    """Resolves MTL and texture names relative to the OBJ's folder in the zip (case-insensitively)."""

    def __init__(self, zf: zipfile.ZipFile, folder: str):
        self.zf, self.folder = zf, folder
        self.names = {n.lower(): n for n in zf.namelist()}

    def get(self, name: str) -> bytes:
        path = posixpath.normpath(posixpath.join(self.folder, name.strip().replace("\\", "/")))
        found = self.names.get(path.lower())
        if found is None:
            raise KeyError(name)
        return self.zf.read(found)

    def namespaced(self, namespace: str) -> _ZipResolver:
        return _ZipResolver(self.zf, posixpath.join(self.folder, namespace))

    def write(self, name: str, data: bytes) -> None:
        raise NotImplementedError("read-only")

    def keys(self) -> Iterator[str]:
        return iter(())


@dataclass(frozen=True)
class ConvertedModel:
    """A model converted into the cache: faces before/after decimation and the conversion time."""

    glb: bytes
    vertices: np.ndarray  # (n, 3) float32, canonical frame
    faces: np.ndarray  # (m, 3) int32
    faces_source: int
    seconds: float


def sh3d_to_canonical(
    vertices: np.ndarray, size_cm: tuple[float, float, float], model_rotation: tuple[float, ...] | None
) -> np.ndarray:
    """Sweet Home 3D placement of raw OBJ vertices, then Y-up cm -> Z-up m with the front facing -Y."""
    v = np.asarray(vertices, dtype=np.float64)
    if model_rotation is not None:
        v = v @ np.asarray(model_rotation, dtype=np.float64).reshape(3, 3).T
    w, d, h = size_cm
    v = _fit_box(v, np.array([w, h, d]), bottom_axis=1)
    return np.stack([v[:, 0], -v[:, 2], v[:, 1]], axis=1) / 100.0


def _fit_box(v: np.ndarray, size: np.ndarray, *, bottom_axis: int) -> np.ndarray:
    """Stretch the bounding box of `v` to `size`, centred on the origin with its bottom on 0 along `bottom_axis`."""
    lo, hi = v.min(axis=0), v.max(axis=0)
    extent = hi - lo
    scale = np.where(extent > 1e-9, size / np.maximum(extent, 1e-12), 1.0)
    out = (v - (lo + hi) / 2) * scale
    out[:, bottom_axis] -= out[:, bottom_axis].min()
    return out


def _face_colors(geom: trimesh.Trimesh) -> np.ndarray:
    """(m, 4) float RGBA in [0, 1] per face: the material colour, times the texture where there is one."""
    material = getattr(geom.visual, "material", None)
    n = len(geom.faces)
    if material is None:
        return np.tile([0.7, 0.7, 0.7, 1.0], (n, 1))
    if isinstance(material, trimesh.visual.material.PBRMaterial):
        material = material.to_simple()
    rgba = np.asarray(material.diffuse, dtype=np.float64) / 255.0
    kwargs = getattr(material, "kwargs", {}) or {}
    if "d" in kwargs:
        rgba[3] = float(np.ravel(kwargs["d"])[0])
    elif "tr" in kwargs:
        rgba[3] = 1.0 - float(np.ravel(kwargs["tr"])[0])
    colors = np.tile(rgba, (n, 1))
    uv = getattr(geom.visual, "uv", None)
    image = getattr(material, "image", None)
    if image is None or uv is None or len(uv) != len(geom.vertices):
        return colors
    tri_uv = np.asarray(uv, dtype=np.float64)[geom.faces]  # (m, 3, 2)
    centre = tri_uv.mean(axis=1, keepdims=True)
    samples = np.concatenate([centre, (tri_uv + centre) / 2], axis=1)  # 4 points per face
    texels = trimesh.visual.color.uv_to_color(samples.reshape(-1, 2), image).reshape(n, 4, 4) / 255.0
    alpha = texels[..., 3:4]
    weight = np.maximum(alpha, 1e-3)
    rgb = (texels[..., :3] * weight).sum(axis=1) / weight.sum(axis=1)
    colors[:, :3] *= rgb
    # alpha-cut textures (leaves): mostly covered faces become opaque, mostly empty ones are dropped later
    colors[:, 3] *= np.where(alpha.mean(axis=1)[:, 0] >= 0.35, 1.0, 0.0)
    return colors


def _kmeans_colors(colors: np.ndarray, weights: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Deterministic weighted k-means of RGB colours: (labels, centres)."""
    unique = np.unique(np.round(colors[:, :3], 3), axis=0)
    k = min(k, len(unique))
    luma = colors[:, :3] @ np.array([0.299, 0.587, 0.114])
    order = np.argsort(luma, kind="stable")
    centres = colors[order[((np.arange(k) + 0.5) / k * len(order)).astype(int)], :3]
    labels = np.zeros(len(colors), dtype=np.int64)
    for _ in range(8):
        dist = ((colors[:, None, :3] - centres[None]) ** 2).sum(-1)
        labels = dist.argmin(axis=1)
        for j in range(k):
            mask = labels == j
            if mask.any():
                centres[j] = np.average(colors[mask, :3], axis=0, weights=weights[mask])
    return labels, centres


def _decimate(vertices: np.ndarray, faces: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    """About `target` faces: quadric decimation, then vertex clustering where non-manifold or doubled
    surfaces (common in these models) stop the quadric collapse."""
    v, f = _cluster(vertices, faces, 0.0)
    if len(f) > target:
        v, f = _quadric(v, f, target)
    diag = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0))) if len(v) else 0.0
    cell = diag / 2000
    while len(f) > 1.25 * target and cell < diag / 20:
        v, f = _cluster(v, f, cell)
        if len(f) > target:
            v, f = _quadric(v, f, target)
        cell *= 2
    return v, f


def _quadric(v: np.ndarray, f: np.ndarray, target: int) -> tuple[np.ndarray, np.ndarray]:
    import fast_simplification

    v2, f2 = fast_simplification.simplify(
        v.astype(np.float32), f.astype(np.int32), target_reduction=1 - target / len(f)
    )
    return _cluster(np.asarray(v2, dtype=np.float64), np.asarray(f2), 0.0)


def _cluster(v: np.ndarray, f: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices sharing a grid cell (exactly equal ones for cell 0); drop degenerate, repeated
    (also reversed: materials are double-sided) and unreferenced elements."""
    keys = np.round(v, 9) if cell <= 0 else np.floor(v / cell)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    merged = np.zeros((len(counts), 3))
    np.add.at(merged, inverse, v)
    merged /= counts[:, None]
    nf = inverse[f]
    nf = nf[(nf[:, 0] != nf[:, 1]) & (nf[:, 1] != nf[:, 2]) & (nf[:, 0] != nf[:, 2])]
    _, first = np.unique(np.sort(nf, axis=1), axis=0, return_index=True)
    nf = nf[np.sort(first)]
    used, remap = np.unique(nf, return_inverse=True)
    return merged[used], remap.reshape(-1, 3)


def _load_obj(zf: zipfile.ZipFile, model: str) -> list[trimesh.Trimesh]:
    try:
        data = zf.read(model)
    except KeyError:
        raise AssetError(f"{model} missing from {Path(zf.filename or '').name}") from None
    try:
        scene = trimesh.load(
            io.BytesIO(data), file_type="obj", resolver=_ZipResolver(zf, posixpath.dirname(model)),
            force="scene", process=False,
        )
    except Exception as e:  # trimesh raises many kinds on broken files
        raise AssetError(f"{model} cannot be parsed: {e!r}") from None
    geoms = [g for g in scene.dump() if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    if not geoms:
        raise AssetError(f"{model} holds no triangles")
    return geoms


def convert_entry(entry: ManifestEntry, zip_path: Path, *, target_faces: int = TARGET_FACES) -> ConvertedModel:
    """Convert one manifest model into the canonical frame: decimated, colours baked, as GLB bytes."""
    start = time.perf_counter()
    try:
        zf = zipfile.ZipFile(zip_path)
    except (OSError, zipfile.BadZipFile) as e:
        raise AssetError(f"{zip_path} cannot be opened: {e}") from None
    with zf:
        geoms = _load_obj(zf, entry.model)
        groups = []  # (vertices, faces, per-face RGBA)
        for g in geoms:
            colors = _face_colors(g)
            keep = colors[:, 3] > 0.02
            if keep.any():
                groups.append((np.asarray(g.vertices, dtype=np.float64), np.asarray(g.faces)[keep], colors[keep]))
    if not groups:
        raise AssetError(f"{entry.model} holds only fully transparent faces")
    faces_source = sum(len(f) for _, f, _ in groups)
    all_vertices = np.concatenate([v for v, _, _ in groups])
    placed = sh3d_to_canonical(all_vertices, entry.size_cm, entry.model_rotation)
    offsets = np.cumsum([0] + [len(v) for v, _, _ in groups])

    budget = target_faces / max(faces_source, 1)
    parts: dict[tuple[int, int, int, int], list[tuple[np.ndarray, np.ndarray]]] = {}
    for i, (_, faces, colors) in enumerate(groups):
        vertices = placed[offsets[i]:offsets[i + 1]]
        target = len(faces) if budget >= 1 else max(MIN_GROUP_FACES, round(len(faces) * budget))
        v, f = _decimate(vertices, faces, target)
        if not len(f):
            continue
        labels = _color_labels(vertices, faces, colors, v, f)
        for label, rgba in labels:
            parts.setdefault(tuple(int(round(c * 255)) for c in rgba), []).append((v, f[label]))
    if not parts:
        raise AssetError(f"{entry.model}: nothing left after decimation")

    # one submesh per colour; then stretch again so decimation never changes the catalog size
    submeshes = []
    for rgba, pieces in sorted(parts.items()):
        mesh = trimesh.util.concatenate([trimesh.Trimesh(v, f, process=False) for v, f in pieces])
        mesh.remove_unreferenced_vertices()
        submeshes.append((rgba, mesh))
    stacked = np.concatenate([m.vertices for _, m in submeshes])
    w, d, h = (s / 100.0 for s in entry.size_cm)
    fitted = _fit_box(stacked, np.array([w, d, h]), bottom_axis=2)
    scene = trimesh.Scene()
    occupancy_v, occupancy_f, offset = [], [], 0
    for i, (rgba, mesh) in enumerate(submeshes):
        mesh = trimesh.Trimesh(fitted[offset:offset + len(mesh.vertices)], mesh.faces, process=False)
        occupancy_v.append(mesh.vertices)
        occupancy_f.append(mesh.faces + offset)
        offset += len(mesh.vertices)
        shaded = trimesh.graph.smooth_shade(mesh, angle=np.radians(35))
        shaded.visual = trimesh.visual.TextureVisuals(material=trimesh.visual.material.PBRMaterial(
            name=f"c{i:02d}", baseColorFactor=rgba, metallicFactor=0.0, roughnessFactor=0.75, doubleSided=True,
            alphaMode="BLEND" if rgba[3] < 250 else "OPAQUE",
        ))
        scene.add_geometry(shaded, geom_name=f"part{i:02d}")
    glb = trimesh.exchange.gltf.export_glb(scene, include_normals=True)
    return ConvertedModel(
        glb=glb,
        vertices=np.concatenate(occupancy_v).astype(np.float32),
        faces=np.concatenate(occupancy_f).astype(np.int32),
        faces_source=faces_source,
        seconds=time.perf_counter() - start,
    )


def _color_labels(
    vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray, new_v: np.ndarray, new_f: np.ndarray
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Colours of the decimated faces: (face mask, RGBA) per colour, clustering textured materials."""
    unique = np.unique(np.round(colors, 3), axis=0)
    if len(unique) == 1:
        return [(np.ones(len(new_f), dtype=bool), colors[0])]
    from scipy.spatial import cKDTree

    tri = vertices[faces]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1) + 1e-12
    labels, centres = _kmeans_colors(colors, area, TEXTURE_CLUSTERS)
    alpha = float(np.average(colors[:, 3], weights=area))
    _, nearest = cKDTree(tri.mean(axis=1)).query(new_v[new_f].mean(axis=1))
    new_labels = labels[nearest]
    return [(new_labels == j, np.append(centres[j], alpha)) for j in range(len(centres)) if (new_labels == j).any()]

"""The runtime library: every manifest model converted once per machine into a versioned cache of GLBs, and
`Sh3dLibrary`, the `AssetLibrary` that serves them (`load_sh3d_library`; None without the package).
"""

from __future__ import annotations

import io
import json
import logging
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import trimesh

from ..assets import (
    INSTANCE_SPLITS,
    AssetError,
    ModelInfo,
    cache_root,
    stable_hash,
)
from ..fileio import atomic_write_bytes, directory_lock, file_sha256
from .catalog import INSTALL_HINT, furniture_dir
from .conversion import TARGET_FACES, convert_entry
from .selection import ManifestEntry, credits_path, is_known_category, manifest_path, read_manifest, write_manifest

log = logging.getLogger(__name__)


CACHE_VERSION = 1  # bump when the conversion changes: caches of other versions are detected and rebuilt


def sh3d_cache_dir() -> Path:
    return cache_root() / "sh3d"


def _read_index(path: Path) -> dict:
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        log.warning("sh3d asset cache index %s is unreadable: rebuilding the cache", path)
        return {}


def _convert_job(args: tuple[ManifestEntry, Path, Path, str]) -> tuple[str, dict]:
    """Convert one model into the cache folder; returns its index record (with "error" on failure)."""
    entry, zip_path, directory, key = args
    base = f"{entry.model_id.removeprefix('sh3d/')}-{key}"
    try:
        model = convert_entry(entry, zip_path)
    except AssetError as e:
        return entry.model_id, {"key": key, "error": str(e)}
    except Exception as e:  # a broken file must skip its model, never stop the library
        return entry.model_id, {"key": key, "error": f"{entry.model} cannot be converted: {e!r}"}
    buf = io.BytesIO()
    np.savez(buf, vertices=model.vertices, faces=model.faces)
    atomic_write_bytes(directory / f"{base}.npz", buf.getvalue())
    atomic_write_bytes(directory / f"{base}.glb", model.glb)
    return entry.model_id, {
        "key": key, "glb": f"{base}.glb", "mesh": f"{base}.npz", "faces": int(len(model.faces)),
        "faces_source": int(model.faces_source), "seconds": round(model.seconds, 3),
    }


def ensure_converted(
    entries: list[ManifestEntry], manifest_hash: str, furniture: Path, directory: Path, *, workers: int = 1
) -> dict[str, dict]:
    """Convert what the cache lacks; returns the index records of the models that converted."""
    with directory_lock(directory):  # parallel processes convert each model once
        index_path = directory / "index.json"
        index = _read_index(index_path)
        if index and index.get("cache_version") != CACHE_VERSION:
            log.warning(
                "sh3d asset cache %s was written by cache version %s (this code writes %s): rebuilding it",
                directory, index.get("cache_version"), CACHE_VERSION,
            )
            index = {}
        old_sources = index.get("sources", {})
        sources: dict[str, dict] = {}
        for zip_name in sorted({e.zip for e in entries}):
            path = furniture / zip_name
            if not path.is_file():
                continue
            st = path.stat()
            old = old_sources.get(zip_name, {})
            same = old.get("size") == st.st_size and old.get("mtime_ns") == st.st_mtime_ns
            sha = old["sha256"] if same and "sha256" in old else file_sha256(path, 16)
            sources[zip_name] = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": sha}

        records: dict[str, dict] = dict(index.get("models", {}))
        jobs = []
        for e in entries:
            if e.zip not in sources:
                records[e.model_id] = {"key": None, "error": f"{furniture / e.zip} not found"}
                continue
            key = stable_hash(CACHE_VERSION, e.to_json(), sources[e.zip]["sha256"])
            rec = records.get(e.model_id, {})
            if rec.get("key") == key and ("error" in rec or _files_present(directory, rec)):
                continue
            jobs.append((e, furniture / e.zip, directory, key))
        if jobs:
            log.info("converting %d Sweet Home 3D models into %s (once per machine)", len(jobs), directory)
            if workers > 1 and len(jobs) > 1:
                with ProcessPoolExecutor(max_workers=workers) as pool:
                    done = list(pool.map(_convert_job, jobs))
            else:
                done = [_convert_job(job) for job in jobs]
            records.update(done)
        wanted = {e.model_id for e in entries}
        records = {m: r for m, r in sorted(records.items()) if m in wanted}
        new_index = {
            "cache_version": CACHE_VERSION, "manifest_hash": manifest_hash, "target_faces": TARGET_FACES,
            "sources": sources, "models": records,
        }
        if new_index != index:
            atomic_write_bytes(index_path, (json.dumps(new_index, indent=1) + "\n").encode())
        _remove_stale(directory, records)
    for model_id, rec in records.items():
        if "error" in rec:
            log.warning("sh3d model %s skipped: %s", model_id, rec["error"])
    return {m: r for m, r in records.items() if "error" not in r}


def _files_present(directory: Path, rec: dict) -> bool:
    return all(name in rec and (directory / rec[name]).is_file() for name in ("glb", "mesh"))


def _remove_stale(directory: Path, records: dict[str, dict]) -> None:
    keep = {rec[k] for rec in records.values() for k in ("glb", "mesh") if k in rec}
    for path in directory.iterdir():
        if path.suffix in (".glb", ".npz") and path.name not in keep:
            path.unlink(missing_ok=True)


# --- the library --------------------------------------------------------------------------------------


class Sh3dLibrary:
    """Sweet Home 3D models converted into the cache; implements `cnav_sapien.assets.AssetLibrary`.

    Examples:
        >>> lib = load_sh3d_library()  # doctest: +SKIP
        >>> [m.model_id for m in lib.models("bed", "eval")]  # doctest: +SKIP
        ['sh3d/blendswap-cc0-bed2', 'sh3d/scopia-iron-bed', ...]
    """

    name = "sh3d"

    def __init__(self, entries: list[ManifestEntry], records: dict[str, dict], directory: Path):
        self.directory = directory
        self._entries = {e.model_id: e for e in entries if e.model_id in records}
        self._records = records
        self._meshes: dict[str, trimesh.Trimesh] = {}

    def model_ids(self) -> list[str]:
        return sorted(self._entries)

    def categories(self) -> list[str]:
        return sorted({e.category for e in self._entries.values()})

    def models(self, category: str, instance_split: str) -> list[ModelInfo]:
        if instance_split not in INSTANCE_SPLITS:
            expected = ", ".join(INSTANCE_SPLITS)
            raise AssetError(f"unknown instance split {instance_split!r} (expected one of: {expected})")
        return [
            self.info(m) for m, e in sorted(self._entries.items())
            if e.category == category and e.instance_split in (instance_split, "both")
        ]

    def entry(self, model_id: str) -> ManifestEntry:
        try:
            return self._entries[model_id]
        except KeyError:
            raise AssetError(f"unknown sh3d model {model_id!r} ({len(self._entries)} models loaded; see "
                             "Sh3dLibrary.model_ids())") from None

    def info(self, model_id: str) -> ModelInfo:
        e = self.entry(model_id)
        w, d, h = e.size_cm
        return ModelInfo(
            model_id=model_id, category=e.category, size=(w / 100.0, d / 100.0, h / 100.0), source="sh3d",
            instance_split=e.instance_split, license=e.license, creator=e.creator,
            faces=int(self._records[model_id]["faces"]), against_wall=e.against_wall,
            elevation=e.elevation_cm / 100.0,
        )

    def elevation(self, model_id: str) -> float:
        """Height (m) at which Sweet Home 3D places the model's bottom (wall-mounted pieces; usually 0)."""
        return self.entry(model_id).elevation_cm / 100.0

    def visual_path(self, model_id: str) -> Path:
        self.entry(model_id)
        return self.directory / self._records[model_id]["glb"]

    def mesh(self, model_id: str) -> trimesh.Trimesh:
        return self._mesh(model_id).copy()

    def collision_hull(self, model_id: str) -> trimesh.Trimesh:
        """The convex hull of the model: a cheap collision shape (it fills the space under tables)."""
        return self._mesh(model_id).convex_hull

    def _mesh(self, model_id: str) -> trimesh.Trimesh:
        if model_id not in self._meshes:
            self.entry(model_id)
            with np.load(self.directory / self._records[model_id]["mesh"]) as data:
                self._meshes[model_id] = trimesh.Trimesh(
                    data["vertices"].astype(np.float64), data["faces"], process=False
                )
        return self._meshes[model_id]

    def stats(self) -> dict:
        """Conversion numbers: models, faces before / after decimation, seconds."""
        recs = [self._records[m] for m in self._entries]
        return {
            "models": len(recs),
            "faces_source": int(sum(r["faces_source"] for r in recs)),
            "faces": int(sum(r["faces"] for r in recs)),
            "faces_max": int(max((r["faces"] for r in recs), default=0)),
            "seconds": round(sum(r["seconds"] for r in recs), 2),
        }


def load_sh3d_library(
    *, furniture: Path | None = None, manifest: Path | None = None, directory: Path | None = None,
    workers: int = 1,
) -> Sh3dLibrary | None:
    """The Sweet Home 3D library, converting the manifest's models into the cache the first time.

    Returns None (after one warning line) where the package is not installed or the manifest is unusable;
    a model whose file is missing or broken is skipped with one warning line.
    """
    furniture = furniture or furniture_dir()
    if not furniture.is_dir() or not any(furniture.glob("*.sh3f")):
        log.warning("Sweet Home 3D furniture not found in %s (%s); using procedural models only",
                    furniture, INSTALL_HINT)
        return None
    try:
        entries, manifest_hash = read_manifest(manifest)
    except AssetError as e:
        log.warning("%s; using procedural models only", e)
        return None
    valid = []
    for e in entries:
        if not is_known_category(e.category):
            log.warning("sh3d model %s skipped: unknown category %r", e.model_id, e.category)
        elif e.instance_split not in (*INSTANCE_SPLITS, "both"):
            log.warning("sh3d model %s skipped: unknown instance split %r", e.model_id, e.instance_split)
        else:
            valid.append(e)
    directory = directory or sh3d_cache_dir()
    records = ensure_converted(valid, manifest_hash, furniture, directory, workers=workers)
    return Sh3dLibrary(valid, records, directory)


def build_and_report(
    *, furniture: Path | None = None, manifest: Path | None = None, credits: Path | None = None,
    convert: bool = False, workers: int = 1,
) -> dict:
    """`scripts/build_sh3d_manifest.py`: write the manifest and credits, print a summary (and convert)."""
    data = write_manifest(furniture, manifest, credits)
    entries = [ManifestEntry.from_json(d) for d in data["models"]]
    print(f"wrote {manifest or manifest_path()} ({len(entries)} models) and {credits or credits_path()}")
    for category in sorted({e.category for e in entries}):
        counts = {s: sum(e.category == category and e.instance_split == s for e in entries)
                  for s in ("train", "eval", "both")}
        print(f"  {category:24s} train {counts['train']:2d}  eval {counts['eval']:2d}  both {counts['both']:2d}")
    if convert:
        logging.basicConfig(format="%(message)s")
        logging.getLogger(__package__).setLevel(logging.INFO)
        start = time.perf_counter()
        lib = load_sh3d_library(furniture=furniture, manifest=manifest, workers=workers)
        if lib is not None:
            s = lib.stats()
            print(f"converted {s['models']} models in {time.perf_counter() - start:.1f} s wall "
                  f"({s['seconds']:.1f} s of conversion): {s['faces_source']} -> {s['faces']} faces "
                  f"(largest model {s['faces_max']})")
    return data

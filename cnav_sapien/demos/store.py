"""On-disk store of expert demonstrations: one directory per (split, preset, stage), written atomically.

Layout (`<root>` is `data/demos`, i.e. `cnav_sapien.assets.data_root() / "demos"`, unless given):

    <root>/<split>/<preset>/stage_<k>/
        manifest.json      format version, arguments, code version, per-episode results, chunks, status
        chunks/chunk_NNNNN/  while collecting: a dumped TensorDictReplayBuffer holding whole trajectories
        .buffer.merging/   while merging: `buffer/` being filled chunk by chunk (the manifest's `merge` says how far)
        buffer/            once complete: the stage's TensorDictReplayBuffer (`dumps`), sorted by episode
    <root>/<split>/<preset>/stats.json, trajectory_lengths.png

Why chunks and a manifest: a chunk is written to a temporary directory and renamed, then the manifest (the
only source of truth) is replaced atomically, so a run killed at any point leaves either a committed chunk
or nothing; on the next run uncommitted leftovers are removed and only episodes missing from the manifest
are collected. A stage loads only once the manifest says `complete`, which is written after `buffer/` is in
place, so an interrupted run can never look complete.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, SliceSampler, TensorDictReplayBuffer

from ..assets import data_root
from ..constants import ACTIONS, NUM_ACTIONS
from ..fileio import atomic_write_bytes

DEMOS_FORMAT = "cnav-demos"
DEMOS_VERSION = 1
MANIFEST = "manifest.json"
# per-step keys of a stored trajectory (README, "Expert demonstrations"): every env observation (rgb, depth,
# gps, compass, tilt, objectgoal, prev_action, expert_action), `action`, the bookkeeping ID_KEYS and
# ("next", NEXT_KEYS)
ID_KEYS = ("traj_id", "t", "scene_id", "episode_index", "category", "stage")
NEXT_KEYS = ("done", "terminated", "truncated", "success", "spl", "reward")
DIGEST_KEYS = ("traj_id", "t", "action", "episode_index")  # checked on load (cheap; catches most damage)
PRESET_ENTRIES = ("stats.json", "trajectory_lengths.png", ".lock")  # .lock: `collect_demos` (fileio.directory_lock)
# collection arguments a manifest omits at their default value (manifests from before the argument existed fit)
ARGUMENT_DEFAULTS = {"expert": "shortest"}


class DemoError(ValueError):
    """Bad collection or loading input, a foreign or mismatched directory, or a corrupt stage; one line."""


class DemoNotFoundError(DemoError, FileNotFoundError):
    """The stage was never collected, or its collection is unfinished (collecting again finishes it)."""


def demos_root(root: str | Path | None = None, expert: str = "shortest") -> Path:
    """`root`, else `data/demos` for the shortest-path expert and `data/demos_<expert>` for another one
    (so demonstrations of both experts can sit side by side)."""
    if root is not None:
        return Path(root)
    return data_root() / ("demos" if expert == "shortest" else f"demos_{expert}")


def preset_dir(split: str, preset: str, root: str | Path | None = None) -> Path:
    return demos_root(root) / split / preset


def stage_dir(split: str, preset: str, stage: int, root: str | Path | None = None) -> Path:
    return preset_dir(split, preset, root) / f"stage_{stage}"


def check_preset_dir(path: Path) -> None:
    """Refuse a `<root>/<split>/<preset>` that is not a directory or holds entries this module did not write."""
    if path.exists() and not path.is_dir():
        raise DemoError(f"{path} is a file, not a demos directory")
    if not path.is_dir():
        return
    foreign = sorted(p.name for p in path.iterdir()
                     if not (p.name in PRESET_ENTRIES or _is_temp(p) or (p.name.startswith("stage_") and p.is_dir())))
    if foreign:
        raise DemoError(f"{path} holds something else ({', '.join(foreign[:3])}); choose another --out")


def _is_temp(path: Path) -> bool:
    """A temporary file of `atomic_write_bytes` left by a killed run (`.<name>.<pid>.tmp`)."""
    return path.name.startswith(".") and path.name.endswith(".tmp") and path.is_file()


def _write_json(path: Path, data: dict) -> None:
    atomic_write_bytes(path, json.dumps(data, indent=1, sort_keys=True).encode())


def read_manifest(directory: Path) -> dict | None:
    """The manifest of a stage directory; None for a missing or empty directory; DemoError for anything else."""
    if directory.exists() and not directory.is_dir():
        raise DemoError(f"{directory} is a file, not a demo stage directory")
    path = directory / MANIFEST
    if not path.exists():
        if directory.is_dir() and any(not _is_temp(p) for p in directory.iterdir()):
            raise DemoError(f"{directory} holds something else (no {MANIFEST}); refusing to touch it")
        return None
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DemoError(f"{path} is not valid JSON ({e}); the stage directory is corrupt") from None
    if not isinstance(manifest, dict) or manifest.get("format") != DEMOS_FORMAT:
        raise DemoError(f"{directory} holds something else ({MANIFEST} is not a {DEMOS_FORMAT} manifest)")
    if manifest.get("version") != DEMOS_VERSION:
        raise DemoError(f"{directory} was written by demos format v{manifest.get('version')} "
                        f"(this code reads v{DEMOS_VERSION}); recollect it into another --out")
    return manifest


CONTENT_KEYS = ("episodes_sha256", "content_version")  # arguments that change when the episodes or houses do


def _mismatch(directory: Path, stored: dict, wanted: dict) -> str | None:
    """One line naming the first differing argument (the caller's own arguments before the content keys)."""
    keys = [k for k in wanted if k not in CONTENT_KEYS] + [k for k in stored if k not in wanted] + list(CONTENT_KEYS)
    for key in keys:
        if stored.get(key, ARGUMENT_DEFAULTS.get(key)) != wanted.get(key, ARGUMENT_DEFAULTS.get(key)):
            if key in CONTENT_KEYS:
                return (f"{directory} was collected from other episodes, houses or expert (the episode files, the "
                        f"house generator or the expert changed since); use another --out or remove that directory")
            return (f"{directory} was collected with {key}={stored.get(key, ARGUMENT_DEFAULTS.get(key))!r} "
                    f"(asked: {key}={wanted.get(key, ARGUMENT_DEFAULTS.get(key))!r}); "
                    f"use another --out or remove that directory")
    return None


def _open_buffer(path: Path, frames: int) -> TensorDictReplayBuffer:
    """A buffer over the memory-mapped storage dumped at `path` (read in place, no copy)."""
    buffer = TensorDictReplayBuffer(storage=LazyMemmapStorage(frames, scratch_dir=path / "storage"))
    buffer.loads(path)
    return buffer


def _dump_buffer(trajectories: list[TensorDictBase], path: Path) -> int:
    """Write the trajectories, one after the other, into a new memory-mapped buffer dumped at `path`."""
    frames = sum(td.shape[0] for td in trajectories)
    buffer = TensorDictReplayBuffer(storage=LazyMemmapStorage(frames, scratch_dir=path / "storage"))
    for td in trajectories:
        buffer.extend(td)
    buffer.dumps(path)
    return frames


def _file_sizes(path: Path) -> dict[str, int]:
    return {str(p.relative_to(path)): p.stat().st_size for p in sorted(path.rglob("*.memmap"))}


def _digest(data: TensorDictBase) -> str:
    h = hashlib.sha256()
    for key in DIGEST_KEYS:
        h.update(np.ascontiguousarray(data[key].numpy().astype(np.int64)).tobytes())
    return h.hexdigest()


def trajectory_bounds(traj_id: torch.Tensor) -> list[tuple[int, int]]:
    """(start, stop) of each run of equal ids in storage order."""
    if traj_id.numel() == 0:
        return []
    _, counts = torch.unique_consecutive(traj_id, return_counts=True)
    stops = torch.cumsum(counts, 0).tolist()
    return list(zip([0, *stops[:-1]], stops, strict=True))


def chunks_bytes(chunks: Path) -> int:
    """Bytes of the memory-mapped storage files under `chunks` (what a merge copies into `buffer/`)."""
    return sum(p.stat().st_size for p in chunks.rglob("*.memmap")) if chunks.is_dir() else 0


FREE_SPACE_MARGIN = 1.02  # the merged buffer drops the chunks' `index` key; 2 % over their bytes leaves slack
MERGE_DIR = ".buffer.merging"
"""where `StageStore.finalize` fills `buffer/` before renaming it (kept across an interrupted merge)"""


def check_free_space(directory: Path, needed: int) -> None:
    """DemoError (one line, nothing removed) when the disk of `directory` has less than `needed` bytes x
    FREE_SPACE_MARGIN free."""
    free = shutil.disk_usage(directory).free
    if free < needed * FREE_SPACE_MARGIN:
        raise DemoError(f"merging {directory}'s chunks needs {needed * FREE_SPACE_MARGIN / 2**30:.1f} GiB free on its "
                        f"disk, {free / 2**30:.1f} GiB are; free some and collect again (the collected chunks are "
                        "kept and only merged)")


class StageStore:
    """Writes one stage: buffers whole trajectories, commits them in chunks, merges them into `buffer/`."""

    def __init__(self, directory: Path, manifest: dict):
        self.directory, self.manifest = directory, manifest
        self._kept: list[TensorDict] = []
        self._results: dict[str, dict] = {}

    @classmethod
    def open(cls, directory: Path, arguments: dict, code: dict, episodes: int) -> StageStore:
        """Open (or create) the stage directory; refuse foreign directories and other arguments."""
        manifest = read_manifest(directory)
        if manifest is None:
            directory.mkdir(parents=True, exist_ok=True)
            manifest = dict(format=DEMOS_FORMAT, version=DEMOS_VERSION, status="partial", arguments=arguments,
                            code=code, episodes=episodes, chunks=[], results={})
            _write_json(directory / MANIFEST, manifest)
        else:
            problem = _mismatch(directory, manifest["arguments"], arguments)
            if problem:
                raise DemoError(problem)
        store = cls(directory, manifest)
        store._remove_uncommitted()
        return store

    @property
    def complete(self) -> bool:
        return self.manifest["status"] == "complete"

    def done_episodes(self) -> set[int]:
        return {int(k) for k in self.manifest["results"]}

    @property
    def buffered_frames(self) -> int:
        return sum(td.shape[0] for td in self._kept)

    def _remove_uncommitted(self) -> None:
        """Leftovers of a killed run that the manifest never recorded (their episodes are collected again)."""
        committed = {c["name"] for c in self.manifest["chunks"]}
        chunks = self.directory / "chunks"
        if chunks.is_dir():
            for p in chunks.iterdir():
                if p.name not in committed or self.complete:
                    shutil.rmtree(p) if p.is_dir() else p.unlink()
            if self.complete:
                chunks.rmdir()
        for p in self.directory.glob(".buffer.tmp-*"):  # the merge of older code (one copy, then rename)
            shutil.rmtree(p)
        if not self.manifest.get("merge") and (self.directory / MERGE_DIR).exists():
            shutil.rmtree(self.directory / MERGE_DIR)
        if not self.complete and not self.manifest.get("merge") and (self.directory / "buffer").exists():
            shutil.rmtree(self.directory / "buffer")  # (with a merge under way, `buffer/` is its finished result)

    def add(self, record: TensorDict | None, result: dict) -> None:
        """Buffer one attempted episode: its trajectory (None for a failed one, which is only recorded)."""
        if record is not None:
            self._kept.append(record)
        self._results[str(result["episode_index"])] = result

    def flush(self) -> bool:
        """Commit the buffered trajectories as one chunk (temp dir + rename, then the manifest)."""
        if not self._results:
            return False
        manifest = json.loads(json.dumps(self.manifest))
        if self._kept:
            (self.directory / "chunks").mkdir(exist_ok=True)
            name = f"chunk_{len(manifest['chunks']):05d}"
            tmp = self.directory / "chunks" / f".{name}.tmp-{os.getpid()}"
            frames = _dump_buffer(self._kept, tmp)
            os.rename(tmp, self.directory / "chunks" / name)
            manifest["chunks"].append(dict(name=name, frames=frames,
                                           episodes=sorted(int(td["episode_index"][0]) for td in self._kept)))
        manifest["results"].update(self._results)
        self._write_manifest(manifest)
        self._kept, self._results = [], {}
        return True

    def finalize(self) -> None:
        """Merge the chunks into `buffer/` (trajectories sorted by episode, `traj_id` 0..N-1), mark complete.

        Streaming, so that the disk never holds two copies of the stage (31 GB of `small_x3` chunks needed 62 GB
        free with a copy-then-delete merge, and a full disk made the memory-mapped writes die of SIGBUS): the plan
        (every trajectory's chunk, rows and place in the sorted buffer) goes into the manifest first; then chunk by
        chunk its trajectories are written at their places in a pre-sized, sparse memory-mapped buffer, the buffer's
        metadata and the manifest record the chunk as merged, and only then is the chunk deleted. The disk holds
        the chunks plus one chunk's copy at most (checked first); a merge interrupted anywhere resumes from the
        manifest at the first chunk it had not recorded, and no committed trajectory exists nowhere."""
        merge = self.manifest.get("merge") or self._plan_merge()
        merged = set(merge["merged"])
        chunks_dir = self.directory / "chunks"
        pending = [c for c in self.manifest["chunks"] if c["name"] not in merged]
        check_free_space(self.directory, max((chunks_bytes(chunks_dir / c["name"]) for c in pending), default=0))
        tmp, frames = self.directory / merge["tmp"], merge["frames"]
        if not pending and not tmp.exists() and (self.directory / "buffer").is_dir():
            os.rename(self.directory / "buffer", tmp)  # renamed, then interrupted before the manifest said so
        if merged and (tmp / "storage" / "storage_metadata.json").exists():
            buffer = _open_buffer(tmp, frames)  # resumed: the chunks merged so far are in place
        else:
            if merged:
                raise DemoError(f"{self.directory}: the manifest says chunks were merged into {tmp.name}, which is "
                                "gone; the stage directory is corrupt (remove it and collect again)")
            shutil.rmtree(tmp, ignore_errors=True)
            buffer = TensorDictReplayBuffer(storage=LazyMemmapStorage(frames, scratch_dir=tmp / "storage"))
        by_chunk: dict[str, list[list]] = {}
        for piece in merge["pieces"]:
            by_chunk.setdefault(piece[0], []).append(piece)
        for chunk in pending:
            path = chunks_dir / chunk["name"]
            if not path.is_dir():
                raise DemoError(f"{self.directory}: chunk {chunk['name']} is neither merged nor on disk; the stage "
                                "directory is corrupt (remove it and collect again)")
            self._merge_chunk(buffer, path, chunk, by_chunk[chunk["name"]])
            buffer.storage._len = frames  # `set` counts writes; every row has its place (sparse until written)
            buffer.dumps(tmp)
            merge = dict(merge, merged=[*merge["merged"], chunk["name"]])
            self._write_manifest(dict(self.manifest, merge=merge))
            shutil.rmtree(path)
        data = buffer.storage[:frames]
        digest = _digest(data.select(*DIGEST_KEYS))
        if (self.directory / "buffer").exists():
            shutil.rmtree(self.directory / "buffer")
        os.rename(tmp, self.directory / "buffer")
        manifest = {k: v for k, v in self.manifest.items() if k != "merge"}
        manifest.update(status="complete", chunks=[], buffer=dict(
            frames=frames, trajectories=merge["trajectories"], files=_file_sizes(self.directory / "buffer"),
            digest=digest))
        self._write_manifest(manifest)
        shutil.rmtree(chunks_dir, ignore_errors=True)

    def _plan_merge(self) -> dict:
        """Where each committed trajectory goes in `buffer/`: [chunk, start, stop, position, traj_id] sorted by
        episode, written to the manifest before anything is copied."""
        pieces = []
        for chunk in self.manifest["chunks"]:
            episodes = _open_buffer(self.directory / "chunks" / chunk["name"], chunk["frames"]).storage[
                :chunk["frames"]]["episode_index"]
            for start, stop in trajectory_bounds(episodes):
                pieces.append((int(episodes[start]), chunk["name"], start, stop))
        if not pieces:
            raise DemoError(f"{self.directory}: every expert trajectory of the stage failed; nothing to keep")
        pieces.sort(key=lambda p: p[0])
        plan, position = [], 0
        for traj_id, (_, name, start, stop) in enumerate(pieces):
            plan.append([name, start, stop, position, traj_id])
            position += stop - start
        merge = dict(tmp=MERGE_DIR, frames=position, trajectories=len(plan), pieces=plan, merged=[])
        self._write_manifest(dict(self.manifest, merge=merge))
        return merge

    @staticmethod
    def _merge_chunk(buffer: TensorDictReplayBuffer, path: Path, chunk: dict, pieces: list[list]) -> None:
        """Write one chunk's trajectories at their planned places (without the chunk's `index`, `traj_id` set)."""
        data = _open_buffer(path, chunk["frames"]).storage[:chunk["frames"]]
        for _, start, stop, position, traj_id in pieces:
            piece = data[start:stop].exclude("index").set("traj_id", torch.full((stop - start,), traj_id))
            buffer.storage.set(torch.arange(position, position + stop - start), piece)

    def _write_manifest(self, manifest: dict) -> None:
        _write_json(self.directory / MANIFEST, manifest)
        self.manifest = manifest


class DemoStage:
    """A collected stage: the `TensorDictReplayBuffer` (`.buffer`), its manifest, trajectory iteration and
    a fixed-length window sampler.

    Examples:
        >>> from cnav_sapien.demos import load_stage
        >>> demos = load_stage("hm3d", "tiny", 1)
        >>> traj = next(demos.iter_trajectories())
        >>> bool(traj["next", "success"][-1]), int(traj["action"][-1])  # every trajectory ends with stop
        (True, 0)
        >>> windows = demos.window_sampler(slice_len=8, batch_size=4).sample()
        >>> windows.shape
        torch.Size([4, 8])
    """

    def __init__(self, directory: Path, manifest: dict, buffer: TensorDictReplayBuffer):
        self.directory, self.manifest, self.buffer = directory, manifest, buffer

    def __len__(self) -> int:
        return self.manifest["buffer"]["frames"]

    def num_trajectories(self) -> int:
        return self.manifest["buffer"]["trajectories"]

    def manifest_digest(self) -> str:
        """Identifies the stage's content (arguments and stored data), e.g. to key caches derived from it."""
        content = json.dumps([self.manifest["arguments"], self.manifest["buffer"]["digest"]], sort_keys=True)
        return hashlib.sha256(content.encode()).hexdigest()[:16]

    @property
    def data(self) -> TensorDictBase:
        """All frames in storage order (memory-mapped)."""
        return self.buffer.storage[: len(self)]

    def trajectory_bounds(self) -> list[tuple[int, int]]:
        return trajectory_bounds(self.data["traj_id"])

    def trajectory_houses(self) -> dict[int, int]:
        """{traj_id: house seed (`scene_id`)} of every stored trajectory."""
        data = self.data
        traj, scene = data["traj_id"].reshape(-1), data["scene_id"].reshape(-1)
        return {int(traj[start]): int(scene[start]) for start, _ in self.trajectory_bounds()}

    def iter_trajectories(self) -> Iterator[TensorDictBase]:
        """Whole trajectories in `traj_id` order, each a TensorDict [T] of memory-mapped views."""
        data = self.data
        for start, stop in self.trajectory_bounds():
            yield data[start:stop]

    def window_sampler(self, slice_len: int, batch_size: int, *, strict_length: bool = False,
                       generator: torch.Generator | None = None) -> TensorDictReplayBuffer:
        """A buffer over the same storage whose `sample()` gives [batch_size, slice_len] windows inside
        trajectories (`SliceSampler` on `traj_id`); windows of shorter trajectories are padded and flagged
        by `("collector", "mask")` unless `strict_length` drops those trajectories."""
        if slice_len < 1 or batch_size < 1:
            raise DemoError(f"slice_len and batch_size must be >= 1 (got {slice_len}, {batch_size})")
        sampler = SliceSampler(slice_len=slice_len, traj_key="traj_id", strict_length=strict_length,
                               cache_values=True, output_layout="batch_time")
        buffer = TensorDictReplayBuffer(storage=self.buffer.storage, sampler=sampler,
                                        batch_size=slice_len * batch_size)
        if generator is not None:
            buffer.set_rng(generator)
        return buffer

    def action_histogram(self) -> dict[str, int]:
        counts = torch.bincount(self.data["action"].reshape(-1), minlength=NUM_ACTIONS)
        return {name: int(c) for name, c in zip(ACTIONS, counts.tolist(), strict=True)}


def open_stage(directory: Path, expect: dict | None = None) -> DemoStage:
    """Load a complete stage directory, checking its manifest, file sizes, length and digest."""
    manifest = read_manifest(directory)
    if manifest is None:
        raise DemoNotFoundError(f"no demos at {directory}; collect them with scripts/collect_demos.py")
    arguments = manifest["arguments"]
    for key, value in (expect or {}).items():
        if value is not None and arguments.get(key) != value:
            raise DemoError(f"{directory} was collected with {key}={arguments.get(key)!r} (asked: {key}={value!r})")
    if manifest["status"] != "complete":
        total = manifest["episodes"]
        raise DemoNotFoundError(f"{directory} is incomplete ({len(manifest['results'])}/{total} episodes collected); "
                        f"run the collection again to finish it")
    info = manifest["buffer"]
    path = directory / "buffer"
    sizes = _file_sizes(path) if path.is_dir() else {}
    for name, size in info["files"].items():
        if sizes.get(name) != size:
            raise DemoError(f"{path / name} is {sizes.get(name, 'missing')} bytes, the manifest says {size}: "
                            f"the buffer is truncated or corrupt; recollect the stage")
    try:
        buffer = _open_buffer(path, info["frames"])
        n = len(buffer)
        digest = _digest(buffer.storage[: info["frames"]])
    except DemoError:
        raise
    except Exception as e:  # noqa: BLE001  (any failure to read the memmaps means a corrupt buffer)
        raise DemoError(f"{path} is corrupt ({type(e).__name__}: {str(e).splitlines()[0][:200]}); "
                        f"recollect the stage") from None
    if n != info["frames"] or digest != info["digest"]:
        raise DemoError(f"{path} holds {n} frames / digest {str(digest)[:12]}, the manifest says "
                        f"{info['frames']} / {str(info['digest'])[:12]}: the buffer is corrupt; recollect the stage")
    return DemoStage(directory, manifest, buffer)

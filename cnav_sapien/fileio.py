"""Atomic file writes: every artefact (episodes, houses, checkpoints, manifests, results) goes through here.

Why: a temporary file in the same folder and `os.replace` mean an interrupted run never leaves a
half-written file that a later run would read as complete.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import sys
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write `data` to `path` through a temporary file in the same folder and `os.replace`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def replace_directory(staging: Path, directory: Path) -> Path:
    """Move the complete folder `staging` to `directory`, replacing an existing one only after the move-aside
    succeeded; `staging` must be on the same file system (create it beside `directory`)."""
    import shutil
    import tempfile

    if directory.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{directory.name}.old.", dir=directory.parent))
        directory.rename(old / directory.name)
        staging.rename(directory)
        shutil.rmtree(old)
    else:
        staging.rename(directory)
    return directory


def first_file_over(root: Path, files: Sequence[Path], limit: int) -> tuple[Path, int] | None:
    """The first of `files` (relative to `root`) with more than `limit` bytes, with its size; None when all fit.
    Why: what goes into git (committed runs, progress commits) has a per-file limit; each caller words its own
    refusal."""
    for rel in files:
        size = (root / rel).stat().st_size
        if size > limit:
            return root / rel, size
    return None


def copy_files_replacing(source: Path, files: Sequence[Path], directory: Path,
                         texts: Mapping[str, str] | None = None) -> Path:
    """Copy `files` (relative to `source`, keeping their sub-folders) and the small text files `texts` (name ->
    content) into a folder written beside `directory`, then put it in `directory`'s place
    (`replace_directory`): an interrupted copy leaves the old folder, never a half-copied one."""
    import shutil
    import tempfile

    directory.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
    try:
        for rel in files:
            (staging / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source / rel, staging / rel)
        for name, text in (texts or {}).items():
            (staging / name).write_text(text)
        replace_directory(staging, directory)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return directory


def file_sha256(path: str | Path, length: int | None = None) -> str:
    """The file's sha256 in hex (its first `length` digits when given), read in 1 MiB pieces: weights and
    checkpoints are MBs, furniture archives more."""
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:length]


@contextmanager
def directory_lock(directory: str | Path, waiting: str | None = None) -> Iterator[None]:
    """An exclusive `flock` on `<directory>/.lock` for the `with` block, so parallel processes writing the same
    folder take turns. The kernel drops the lock when its holder dies (even on kill -9), so a crash never
    leaves a stale lock. `waiting` is printed to stderr once when another process holds it (why we block)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    with (directory / ".lock").open("w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if waiting:
                print(waiting, file=sys.stderr, flush=True)
            fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)

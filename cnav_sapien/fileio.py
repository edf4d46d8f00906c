"""Atomic file writes: every artefact (episodes, houses, checkpoints, manifests, results) goes through here.

Why: a temporary file in the same folder and `os.replace` mean an interrupted run never leaves a
half-written file that a later run would read as complete.
"""

from __future__ import annotations

import os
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

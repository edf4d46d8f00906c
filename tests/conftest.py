"""Shared test set-up: data and caches go to one temporary folder per test session (never to data/)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

_TMP = tempfile.mkdtemp(prefix="cnav-test-")
# asset conversions are keyed caches, safe to share between runs; everything else is per session
os.environ.setdefault("CNAV_CACHE", str(Path(__file__).resolve().parent.parent / "data" / "cache" / "assets"))
os.environ.setdefault("CNAV_DATA", _TMP)
os.environ.setdefault("LP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
if os.environ.get("PYTEST_XDIST_WORKER"):
    # `make test` runs two workers on the two cores: torch with two threads per worker collapses when the other
    # worker holds the second core (set before torch is imported, so its default is one thread)
    os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(scope="module")
def one_thread():
    """One torch thread for a module: small models train faster on one thread than on two contended ones.
    Modules opt in with `pytestmark = pytest.mark.usefixtures("one_thread")`."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)

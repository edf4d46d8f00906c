"""What a result was computed with: the Python, the versions of the libraries it depends on and the machine's
CPU count, recorded beside the result (a run's `config.json`, each finished stage's `done.json`).

Why: committed benchmark runs span machines and sessions (a run's stages may be trained on different
machines), and a number that differs between two runs can only be traced to a library change if each run
says which libraries it ran on; `constraints.txt` pins what a fresh install gets, this records what a run had.
"""

from __future__ import annotations

import importlib.metadata
import os
import platform

RECORDED_PACKAGES = ("cnav-sapien", "torch", "torchrl", "tensordict", "mani-skill", "sapien", "numpy", "gymnasium")
"""the distributions whose versions change what a run trains, renders or measures"""


def package_versions(names: tuple[str, ...] = RECORDED_PACKAGES) -> dict[str, str | None]:
    """`{distribution: version}` for `names`; None for one that is not installed (recorded, not an error:
    a record must never stop a run)."""
    versions: dict[str, str | None] = {}
    for name in names:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def environment() -> dict:
    """The record a result keeps of where it was computed: Python, package versions, CPU count."""
    return {"python": platform.python_version(), "packages": package_versions(), "cpus": os.cpu_count()}

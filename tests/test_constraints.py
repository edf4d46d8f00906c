"""constraints.txt pins every package `make setup` installs, so a fresh machine gets the benchmark's libraries.

Each session may run on a fresh machine; without pins pip takes the newest release of every unpinned
dependency (ray went from 2.60 to 2.61 between two grid sessions), and a committed run could no
longer be rerun with the libraries that made it.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

try:  # the standard library from Python 3.11; the project supports 3.10, which has it as `tomli`
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - Python 3.10
    tomllib = pytest.importorskip("tomli")

ROOT = Path(__file__).resolve().parents[1]


def _name(requirement: str) -> str:
    """The normalised distribution name of a requirement string ("mani-skill==3.0.1" -> "mani-skill")."""
    return re.split(r"[\s<>=!~;\[]", requirement.strip(), maxsplit=1)[0].lower().replace("_", "-")


def _pins() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        assert "==" in line, f"constraints.txt: {line!r} is not an exact pin"
        name, version = line.split("==", 1)
        pins[_name(name)] = version
    return pins


def test_every_dependency_of_the_package_and_its_extras_is_pinned():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    requirements = list(project["dependencies"])
    for extra in project["optional-dependencies"].values():
        requirements += [r for r in extra if _name(r) != "cnav-sapien"]
    pins = _pins()
    unpinned = sorted({_name(r) for r in requirements} - set(pins))
    assert not unpinned, f"not in constraints.txt (run make lock): {unpinned}"


def test_the_torch_pin_is_the_cpu_wheel_the_makefile_installs_first():
    makefile = (ROOT / "Makefile").read_text()
    first = re.search(r"install -q torch==(\S+)", makefile)
    assert first is not None, "the Makefile no longer installs torch first"
    assert _pins()["torch"] == first.group(1)
    assert "-c constraints.txt" in makefile

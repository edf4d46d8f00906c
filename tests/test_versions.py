"""The environment record a run keeps (cnav_sapien.versions)."""

import importlib.metadata
import platform

from cnav_sapien.versions import RECORDED_PACKAGES, environment, package_versions


def test_package_versions_match_the_installed_distributions():
    versions = package_versions()
    assert set(versions) == set(RECORDED_PACKAGES)
    assert versions["torch"] == importlib.metadata.version("torch")
    assert versions["sapien"] == importlib.metadata.version("sapien")


def test_a_missing_distribution_is_recorded_as_none_not_raised():
    assert package_versions(("no-such-distribution-cnav",)) == {"no-such-distribution-cnav": None}


def test_environment_names_python_and_cpus():
    record = environment()
    assert record["python"] == platform.python_version() and record["cpus"] >= 1
    assert record["packages"]["numpy"] == importlib.metadata.version("numpy")

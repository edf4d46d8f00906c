"""cnav-sapien: continual object-goal navigation (C-Nav) rendered with SAPIEN / ManiSkill3.

Importing the package registers the camera robot and `CNavObjectNav-v1` with ManiSkill.
"""

from . import robot  # noqa: F401  (registers the agent)
from .envs import CNavObjectNavEnv  # noqa: F401  (registers the env)

__all__ = ["CNavObjectNavEnv"]


def __getattr__(name: str):  # `cnav_sapien.make_torchrl_env`, imported on first use (torchrl is slow to import)
    if name == "make_torchrl_env":
        from .torchrl_env import make_torchrl_env

        return make_torchrl_env
    raise AttributeError(f"module 'cnav_sapien' has no attribute {name!r}")

"""cnav-sapien: continual object-goal navigation (C-Nav) rendered with SAPIEN / ManiSkill3.

Importing the package registers the camera robot and `CNavObjectNav-v1` with ManiSkill.
"""

from . import robot  # noqa: F401  (registers the agent)
from .envs import CNavObjectNavEnv  # noqa: F401  (registers the env)

__all__ = ["CNavObjectNavEnv"]

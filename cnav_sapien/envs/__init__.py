"""ManiSkill environments of cnav-sapien (importing registers them)."""

from .objectnav import CNavObjectNavEnv, EnvConfigError

__all__ = ["CNavObjectNavEnv", "EnvConfigError"]

"""Planar angle helpers shared by the env, the expert and the training-time pose transforms.

One formula in one place: the env's compass, the expert's plan and `agents.random_start`'s re-expressed
compass must wrap identically, or a cropped trajectory would not look like one the env produced.
"""

from __future__ import annotations

import math


def wrap_angle(a):
    """`a` wrapped into [-pi, pi) radians; a float or a torch tensor (Python `%` floors for both)."""
    return (a + math.pi) % (2 * math.pi) - math.pi

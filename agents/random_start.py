"""Random-start cropping of training trajectories: a regulariser against the step-count prior of BC.

Why: a policy cloned from a few hundred short demonstrations learns *when* the expert stops (about a
demonstration's length after the start, and a GPS displacement of a few metres) more easily than *why* (the
goal is close in view). In unseen houses it then stops early, far from the goal (README, issue-5 bar).
Training some trajectories from a random frame, as if the episode had begun there, makes the step count and
the distance from the start unreliable cues, so the stop has to come from what the agent sees.

A cropped trajectory looks exactly like one that started at frame `offset`: GPS (forward, left metres in the
start frame) and compass (radians relative to the start heading) are re-expressed relative to the pose at
`offset` with the same formula the env uses, and the first previous action is "none". Everything else (features,
labels, tilt, goal) is unchanged. BEV maps cached from the original start keep the history before the crop
(they are egocentric, so this only looks like an agent that had explored more).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from cnav_sapien.constants import NO_PREV_ACTION
from cnav_sapien.geometry import wrap_angle


def restart_trajectory(trajectory: TensorDictBase, offset: int) -> TensorDictBase:
    """`trajectory[offset:]` with pose and previous action as if the episode had started at `offset`."""
    length = int(trajectory.batch_size[0])
    if not 0 <= offset < length:
        raise ValueError(f"offset {offset} outside a trajectory of {length} steps")
    out = trajectory[offset:].clone()
    if offset == 0:
        return out
    gps, compass = out.get("gps"), out.get("compass")
    theta = compass[0, 0]  # heading at the new start, relative to the old start
    d = gps - gps[0]  # displacement in the old start frame (forward, left)
    c, s = torch.cos(theta), torch.sin(theta)
    out.set("gps", torch.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], dim=-1))
    out.set("compass", wrap_angle(compass - theta))
    prev = out.get("prev_action").clone()
    prev[0] = NO_PREV_ACTION
    out.set("prev_action", prev)
    return out


def random_offset(length: int, generator: torch.Generator | None = None) -> int:
    """A start frame drawn uniformly from all but the last one (a cropped trajectory keeps >= 2 steps)."""
    if length < 2:
        return 0
    return int(torch.randint(0, length - 1, (1,), generator=generator))

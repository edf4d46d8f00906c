"""Random-start cropping: a cropped trajectory looks like an episode that began at the crop."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from agents.batches import TrajectoryBatches
from agents.random_start import random_offset, restart_trajectory
from cnav_sapien.constants import NO_PREV_ACTION


def env_pose(x, y, yaw, start):
    """GPS (forward, left) and compass relative to `start` = (x0, y0, yaw0): the env's formula."""
    x0, y0, yaw0 = start
    dx, dy = x - x0, y - y0
    c, s = math.cos(yaw0), math.sin(yaw0)
    return [c * dx + s * dy, -s * dx + c * dy], (yaw - yaw0 + math.pi) % (2 * math.pi) - math.pi


def walk(n=7, seed=0):
    g = torch.Generator().manual_seed(seed)
    xs = torch.cumsum(torch.rand(n, generator=g), 0).tolist()
    ys = torch.cumsum(torch.rand(n, generator=g) - 0.5, 0).tolist()
    yaws = (torch.rand(n, generator=g) * 6 - 3).tolist()
    return list(zip(xs, ys, yaws, strict=True))


def as_trajectory(poses, start):
    gps, compass = zip(*(env_pose(x, y, yaw, start) for x, y, yaw in poses), strict=True)
    n = len(poses)
    return TensorDict({"gps": torch.tensor(gps), "compass": torch.tensor(compass)[:, None],
                       "prev_action": torch.arange(n) % 4, "action": torch.arange(n) % 3,
                       "rgb_feat": torch.randn(n, 5)}, batch_size=[n])


def test_restart_equals_an_episode_started_at_the_offset():
    poses = walk()
    full = as_trajectory(poses, poses[0])
    for offset in range(len(poses)):
        cropped = restart_trajectory(full, offset)
        expected = as_trajectory(poses[offset:], poses[offset])
        assert torch.allclose(cropped["gps"], expected["gps"], atol=1e-5)
        assert torch.allclose(cropped["compass"], expected["compass"], atol=1e-5)
        assert torch.equal(cropped["rgb_feat"], full["rgb_feat"][offset:])
        assert torch.equal(cropped["action"], full["action"][offset:])
        if offset:
            assert int(cropped["prev_action"][0]) == NO_PREV_ACTION
            assert torch.equal(cropped["prev_action"][1:], full["prev_action"][offset + 1:])
    assert torch.equal(full["prev_action"], torch.arange(len(poses)) % 4)  # the cached trajectory is untouched
    with pytest.raises(ValueError, match="outside"):
        restart_trajectory(full, len(poses))


def test_random_offset_keeps_two_steps():
    g = torch.Generator().manual_seed(0)
    offsets = {random_offset(5, g) for _ in range(200)}
    assert offsets == {0, 1, 2, 3} and random_offset(1, g) == 0


def test_batches_crop_with_the_given_probability():
    trajectories = [as_trajectory(walk(20, seed=i), walk(20, seed=i)[0]) for i in range(40)]
    plain = TrajectoryBatches(trajectories, 40, generator=torch.Generator().manual_seed(0))
    assert int(next(iter(plain))["mask"].sum()) == 40 * 20
    half = TrajectoryBatches(trajectories, 40, generator=torch.Generator().manual_seed(0), random_start=0.5)
    lengths = next(iter(half))["mask"].sum(1)
    assert 8 <= int((lengths < 20).sum()) <= 32  # about half cropped (P(crop at 0) = 1/19 aside)
    with pytest.raises(ValueError, match="random_start"):
        TrajectoryBatches(trajectories, 4, random_start=1.5)


def test_wrap_angle_is_one_formula_for_floats_and_tensors():
    import math

    from cnav_sapien.geometry import wrap_angle

    angles = [-7.0, -math.pi, -0.5, 0.0, math.pi, 3.5, 12.0]
    wrapped = wrap_angle(torch.tensor(angles, dtype=torch.float64))
    assert torch.allclose(wrapped, torch.tensor([wrap_angle(a) for a in angles], dtype=torch.float64))
    assert all(-math.pi <= w < math.pi for w in wrapped.tolist()) and wrap_angle(math.pi) == -math.pi

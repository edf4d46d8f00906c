"""Egocentric BEV maps from depth and pose: geometry on a synthetic room, frames, and step == sequence."""

from __future__ import annotations

import math

import torch

from agents.bev_map import BevConfig, BevMapper, bev_maps
from cnav_sapien.constants import NAV

H = W = 64
CONFIG = BevConfig()
CENTRE = CONFIG.size // 2


def room_depth(wall_m: float, tilt: float = 0.0) -> torch.Tensor:
    """z-depth [H, W, 1] of a flat floor and a wall `wall_m` ahead, across the view, for a camera pitched by
    `tilt` (the wall is the plane x = wall_m of the body frame, so columns do not matter)."""
    focal = (W / 2) / math.tan(math.radians(NAV.hfov_deg) / 2)
    rows = torch.arange(H, dtype=torch.float32) + 0.5 - H / 2
    up_c = (-rows / focal).view(H, 1)
    fwd = math.cos(tilt) - up_c * math.sin(tilt)  # ray (z = 1) in the body frame
    up = math.sin(tilt) + up_c * math.cos(tilt)
    z_wall = wall_m / fwd.clamp(min=1e-6)
    z_floor = torch.where(up < 0, NAV.camera_height_m / (-up).clamp(min=1e-6), torch.full_like(up, 1e9))
    return torch.minimum(z_wall, z_floor).expand(H, W).unsqueeze(-1).clone()


def wall_cells(obstacle: torch.Tensor) -> torch.Tensor:
    return obstacle.nonzero()


def test_wall_ahead_and_floor_explored():
    maps = bev_maps(room_depth(2.1).unsqueeze(0), torch.zeros(1, 2), torch.zeros(1, 1), torch.zeros(1))
    obstacle, explored = maps[0, 0], maps[0, 1]
    rows = wall_cells(obstacle)[:, 0].unique()
    assert rows.tolist() == [CENTRE - 11]  # 2.1 m ahead: the 11th cell of 0.2 m
    assert explored[CENTRE - 8, CENTRE] == 1 and explored[CENTRE + 2, CENTRE] == 0  # floor ahead, not behind
    assert obstacle[:, CENTRE].sum() == 1


def test_tilted_camera_sees_the_same_wall():
    maps = bev_maps(room_depth(2.1, tilt=math.radians(-30)).unsqueeze(0), torch.zeros(1, 2), torch.zeros(1, 1),
                    torch.tensor([math.radians(-30)]))
    assert wall_cells(maps[0, 0])[:, 0].unique().tolist() == [CENTRE - 11]


def test_turning_left_puts_the_old_wall_on_the_right_and_moving_brings_it_closer():
    depth = torch.stack([room_depth(2.1), torch.zeros(H, W, 1), torch.zeros(H, W, 1)])
    gps = torch.tensor([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]])
    compass = torch.tensor([[0.0], [math.pi / 2], [0.0]])
    maps = bev_maps(depth, gps, compass, torch.zeros(3))
    turned = wall_cells(maps[1, 0])
    assert turned[:, 1].unique().tolist() == [CENTRE + 10]  # 2.1 m to the right (columns grow rightwards)
    moved = wall_cells(maps[2, 0])
    assert moved[:, 0].unique().tolist() == [CENTRE - 6]  # 1 m closer: 1.1 m ahead


def test_map_at_t_only_uses_steps_up_to_t():
    depth = torch.stack([torch.zeros(H, W, 1), room_depth(2.1)])
    maps = bev_maps(depth, torch.zeros(2, 2), torch.zeros(2, 1), torch.zeros(2))
    assert maps[0].sum() == 0 and maps[1, 0].sum() > 0


def test_batched_sequence_equals_step_by_step_mapper():
    g = torch.Generator().manual_seed(0)
    b, t = 2, 12
    depth = torch.rand(b, t, H, W, 1, generator=g) * 6
    gps = (torch.randn(b, t, 2, generator=g) * 0.3).cumsum(1)
    compass = torch.randn(b, t, 1, generator=g)
    tilt = torch.randint(-1, 2, (b, t), generator=g).float() * math.radians(30)
    sequence = bev_maps(depth, gps, compass, tilt)
    assert sequence.shape == (b, t, 2, CONFIG.size, CONFIG.size)
    mapper = BevMapper(b)
    steps = torch.stack([mapper.step(depth[:, i], gps[:, i], compass[:, i], tilt[:, i]) for i in range(t)], dim=1)
    assert torch.equal(steps, sequence)
    mapper.reset(torch.tensor([0]))
    again = mapper.step(torch.zeros(b, H, W, 1), gps[:, -1], compass[:, -1], tilt[:, -1])
    assert again[0].sum() == 0 and torch.equal(again[1], sequence[1, -1])

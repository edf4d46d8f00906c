"""Egocentric top-down (BEV) maps accumulated from depth images and pose: the extra input of the bev arch.

Conventions (those of the env's observations):
- `gps` [.., 2]: position in metres in the *start frame*: x forward along the start heading, y to the left;
- `compass` [.., 1] (or [..]): heading in radians relative to the start, counter-clockwise positive
  (`turn_left` adds +30 degrees);
- `tilt` [..]: camera pitch in radians, positive looking up; `depth` [.., H, W, 1]: z-depth in metres along
  the optical axis, pinhole with horizontal fov `NAV.hfov_deg`, square pixels, camera `NAV.camera_height_m`
  above the floor; 0 or >= `NAV.depth_max_m` means no return.

Channels: 0 = obstacle (a point between `obstacle_min_m` and `obstacle_max_m` above the floor fell in the
cell), 1 = explored (any point at most `obstacle_max_m` high fell in the cell). The map at step t holds the
observations of steps <= t, expressed in the agent's frame at t: the agent is at the centre, facing row 0
(up), its left towards column 0.

Why a fixed world grid: observations are binned into a start-centred grid of `world_radius_m`, so the
whole-trajectory function (`bev_maps`, used when caching features) and the step-by-step `BevMapper`
(rollout) produce identical maps.

Examples:
    >>> import torch
    >>> from agents.bev_map import bev_maps
    >>> T = 5
    >>> maps = bev_maps(torch.full((T, 128, 128, 1), 2.0), torch.zeros(T, 2), torch.zeros(T, 1), torch.zeros(T))
    >>> maps.shape
    torch.Size([5, 2, 32, 32])
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from cnav_sapien.constants import NAV

BEV_CHANNELS: tuple[str, ...] = ("obstacle", "explored")


@dataclass(frozen=True)
class BevConfig:
    """Size and resolution of the egocentric map and of the start-centred accumulation grid."""

    size: int = 32
    cell_m: float = 0.2
    world_radius_m: float = 32.0
    obstacle_min_m: float = NAV.body_band_m[0]  # the robot's body band, as the simulator's collision grid
    obstacle_max_m: float = NAV.body_band_m[1]
    pixel_stride: int = 4

    @property
    def world_cells(self) -> int:
        return int(math.ceil(2 * self.world_radius_m / self.cell_m))


def _yaw(compass: torch.Tensor) -> torch.Tensor:
    return compass[..., 0] if compass.ndim and compass.shape[-1] == 1 else compass


def _project(depth: torch.Tensor, gps: torch.Tensor, yaw: torch.Tensor, tilt: torch.Tensor, config: BevConfig
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Depth [N, H, W, 1] -> world-grid cell ids [N, P] and obstacle / explored flags [N, P]."""
    s = config.pixel_stride
    h, w = depth.shape[1], depth.shape[2]
    z = depth[:, s // 2::s, s // 2::s, 0].float()
    focal = (w / 2) / math.tan(math.radians(NAV.hfov_deg) / 2)
    rows = torch.arange(s // 2, h, s, device=depth.device, dtype=torch.float32) + 0.5 - h / 2
    cols = torch.arange(s // 2, w, s, device=depth.device, dtype=torch.float32) + 0.5 - w / 2
    fwd = z
    left = -cols.view(1, 1, -1) * z / focal
    up = -rows.view(1, -1, 1) * z / focal
    cos_t, sin_t = torch.cos(tilt).view(-1, 1, 1), torch.sin(tilt).view(-1, 1, 1)
    bx = fwd * cos_t - up * sin_t
    height = NAV.camera_height_m + fwd * sin_t + up * cos_t
    cos_y, sin_y = torch.cos(yaw).view(-1, 1, 1), torch.sin(yaw).view(-1, 1, 1)
    wx = gps[:, 0].view(-1, 1, 1) + bx * cos_y - left * sin_y
    wy = gps[:, 1].view(-1, 1, 1) + bx * sin_y + left * cos_y
    cells, inside = _cells(wx.flatten(1), wy.flatten(1), config)
    valid = (z > NAV.depth_min_m) & (z < NAV.depth_max_m)
    valid = valid.flatten(1) & inside
    height = height.flatten(1)
    explored = valid & (height <= config.obstacle_max_m)
    obstacle = explored & (height >= config.obstacle_min_m)
    return cells, obstacle, explored


def _cells(x: torch.Tensor, y: torch.Tensor, config: BevConfig) -> tuple[torch.Tensor, torch.Tensor]:
    g = config.world_cells
    ix = torch.floor((x + config.world_radius_m) / config.cell_m).long()
    iy = torch.floor((y + config.world_radius_m) / config.cell_m).long()
    inside = (ix >= 0) & (ix < g) & (iy >= 0) & (iy < g)
    return (ix.clamp(0, g - 1) * g + iy.clamp(0, g - 1)), inside


def _ego_cells(gps: torch.Tensor, yaw: torch.Tensor, config: BevConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """World-grid cell id [N, S*S] under each egocentric cell centre, and whether it lies inside the grid."""
    n = config.size
    centre = (n / 2 - torch.arange(n, device=gps.device, dtype=torch.float32) - 0.5) * config.cell_m
    fwd = centre.view(n, 1).expand(n, n).reshape(1, -1)
    left = centre.view(1, n).expand(n, n).reshape(1, -1)
    cos_y, sin_y = torch.cos(yaw).view(-1, 1), torch.sin(yaw).view(-1, 1)
    wx = gps[:, 0:1].float() + fwd * cos_y - left * sin_y
    wy = gps[:, 1:2].float() + fwd * sin_y + left * cos_y
    return _cells(wx, wy, config)


def bev_maps(depth: torch.Tensor, gps: torch.Tensor, compass: torch.Tensor, tilt: torch.Tensor, *,
             config: BevConfig = BevConfig()) -> torch.Tensor:
    """Egocentric maps [..., T, 2, S, S] (float 0/1) of whole trajectories [..., T] in one vectorised pass.

    Each world cell records the first step that observed it (a scatter-min over all steps); the map at t
    reads the cells under the egocentric grid at t and keeps those first observed at a step <= t.
    """
    lead, t_len = depth.shape[:-4], depth.shape[-4]
    b = math.prod(lead)
    depth = depth.reshape(b * t_len, *depth.shape[-3:])
    gps = gps.reshape(b * t_len, 2).float()
    yaw = _yaw(compass).reshape(b * t_len).float()
    tilt = tilt.reshape(b * t_len).float()
    cells, obstacle, explored = _project(depth, gps, yaw, tilt, config)
    g2 = config.world_cells ** 2
    steps = torch.arange(t_len, device=depth.device, dtype=torch.int32).repeat(b).view(-1, 1)
    offset = (torch.arange(b, device=depth.device).repeat_interleave(t_len) * g2).view(-1, 1)
    ego, ego_inside = _ego_cells(gps, yaw, config)
    maps = []
    for flags in (obstacle, explored):
        first = torch.full((b * g2,), t_len, dtype=torch.int32, device=depth.device)
        idx = (cells + offset)[flags]
        first.scatter_reduce_(0, idx, steps.expand_as(cells)[flags], reduce="amin")
        seen = first[ego + offset] <= steps
        maps.append(seen & ego_inside)
    out = torch.stack(maps, dim=1).float().view(*lead, t_len, len(BEV_CHANNELS), config.size, config.size)
    return out


class BevMapper:
    """Step-by-step version of `bev_maps` for rollouts: one accumulation grid per environment.

    Examples:
        >>> import torch
        >>> mapper = BevMapper(batch_size=2)
        >>> m = mapper.step(torch.full((2, 128, 128, 1), 2.0), torch.zeros(2, 2), torch.zeros(2, 1), torch.zeros(2))
        >>> m.shape
        torch.Size([2, 2, 32, 32])
    """

    def __init__(self, batch_size: int, *, config: BevConfig = BevConfig(), device: str | torch.device = "cpu"):
        self.config = config
        self.grid = torch.zeros(batch_size, len(BEV_CHANNELS), config.world_cells ** 2, dtype=torch.bool,
                                device=device)

    def reset(self, env_ids: torch.Tensor | None = None) -> None:
        """Forget the maps of `env_ids` (all environments by default), e.g. at a new episode."""
        if env_ids is None:
            self.grid.zero_()
        else:
            self.grid[env_ids] = False

    def step(self, depth: torch.Tensor, gps: torch.Tensor, compass: torch.Tensor, tilt: torch.Tensor
             ) -> torch.Tensor:
        """Add the observations [B, ...] of this step and return the egocentric maps [B, 2, S, S]."""
        b = depth.shape[0]
        gps, yaw, tilt = gps.float(), _yaw(compass).reshape(b).float(), tilt.reshape(b).float()
        cells, obstacle, explored = _project(depth, gps, yaw, tilt, self.config)
        ego, ego_inside = _ego_cells(gps, yaw, self.config)
        maps = []
        for ch, flags in enumerate((obstacle, explored)):
            rows = torch.arange(b, device=depth.device).view(-1, 1).expand_as(cells)
            self.grid[rows[flags], ch, cells[flags]] = True
            maps.append(self.grid[:, ch].gather(1, ego) & ego_inside)
        n = self.config.size
        return torch.stack(maps, dim=1).float().view(b, len(BEV_CHANNELS), n, n)

"""A metric map built from the agent's own depth and pose: an open3d point cloud, fused over an episode, and
the 2-D grid (obstacle / free / unknown) projected from it, for the zero-shot frontier agent.

Only what the agent senses goes in: the depth image, `gps` / `compass` (position and heading in the episode's
start frame) and the camera's `tilt` -- never the simulator's geometry. Frames and conventions are those of the
env's observations (`agents.bev_map` documents them): the *episode frame* has x forward along the start
heading, y to the left, z up from the floor; the camera sits `NAV.camera_height_m` above the floor, pitched by
`tilt` (positive up), a pinhole with horizontal field of view `NAV.hfov_deg` and square pixels; depth is
z-depth along the optical axis in metres, 0 or >= `NAV.depth_max_m` meaning no return.

Why open3d: back-projecting a depth image through intrinsics and a pose
(`PointCloud.create_from_depth_image`) and fusing clouds by voxel down-sampling (`voxel_down_sample`) are the
calls it is made for; the 2-D grid is a histogram of the fused points in the robot's height band. Free space
is carved along the rays from the camera to what each pixel hit (cells a ray passed over, below the robot's
height, before it hit): floor points alone leave the first metre in front of the camera unknown, since at
tilt 0 the floor is in view only from 1.07 m on.

Examples:
    >>> import numpy as np
    >>> m = PointMap()
    >>> depth = np.full((128, 128), 3.0, dtype=np.float32)   # a wall 3 m ahead
    >>> _ = m.integrate(depth, gps=(0.0, 0.0), yaw=0.0, tilt=0.0)
    >>> wall = m.grid_cell(3.05, 0.0)
    >>> bool(m.obstacle[wall]), bool(m.free[m.grid_cell(1.5, 0.0)])
    (True, True)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cnav_sapien.constants import NAV


class MapError(ValueError):
    """Bad map options or inputs (one line)."""


def _open3d():
    try:
        import open3d as o3d
    except ImportError:  # pragma: no cover - the package declares it
        raise MapError("the frontier agent's map needs open3d: pip install 'cnav-sapien[map]'") from None
    return o3d


@dataclass(frozen=True)
class MapConfig:
    """Resolution and extent of the fused cloud and the grid.

    cell_m: grid cell (10 cm: a 1 m door is 10 cells, the robot's 0.18 m radius about 2).
    radius_m: the grid spans [-radius, radius]^2 around the start; houses here are at most 13 m across, so the
        whole house fits from any start.
    voxel_m: voxel size of the fused cloud (one cell: a voxel keeps the mean of its points, so a wall stays on its
        plane, and a house of ~600 m^2 of surfaces stays under ~60k points).
    pixel_stride: back-project every n-th pixel in each direction (2: 4,096 of 16,384 points per 128^2 frame).
    obstacle_min_m / obstacle_max_m: heights above the floor that block the robot (its body's band).
    carve_max_m: free space is carved along each ray at most this far (depth gets noisy and sparse beyond).
    carve_stride: carve along every n-th back-projected point only (rays of neighbouring pixels cross the
        same cells; 2 keeps 1,024 rays of a 128^2 frame and the carving at ~4 ms).
    fuse_every: frames gathered before they are voxel-down-sampled into the fused cloud (each fusion costs
        a pass over the whole cloud; once per frame it dominated a step at ~150 ms by the end of an episode).
    """

    cell_m: float = 0.1
    radius_m: float = 16.0
    voxel_m: float = 0.1
    pixel_stride: int = 2
    obstacle_min_m: float = NAV.body_band_m[0]
    obstacle_max_m: float = NAV.body_band_m[1]
    carve_max_m: float = 5.0
    carve_stride: int = 2
    fuse_every: int = 25
    depth_max_m: float = NAV.depth_max_m

    def __post_init__(self) -> None:
        for name in ("cell_m", "radius_m", "voxel_m", "carve_max_m", "depth_max_m"):
            if not float(getattr(self, name)) > 0:
                raise MapError(f"MapConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.pixel_stride < 1:
            raise MapError(f"MapConfig.pixel_stride must be >= 1, got {self.pixel_stride}")
        if not self.obstacle_min_m < self.obstacle_max_m:
            raise MapError(f"MapConfig.obstacle_min_m ({self.obstacle_min_m}) must be below obstacle_max_m "
                           f"({self.obstacle_max_m})")

    @property
    def cells(self) -> int:
        return int(math.ceil(2 * self.radius_m / self.cell_m))


def focal_px(width: int, hfov_deg: float = NAV.hfov_deg) -> float:
    """The pinhole's focal length in pixels for an image `width` pixels wide."""
    return (width / 2) / math.tan(math.radians(hfov_deg) / 2)


def camera_to_episode(gps: tuple[float, float], yaw: float, tilt: float,
                      height_m: float = NAV.camera_height_m) -> np.ndarray:
    """4x4 pose of the camera in the episode frame, camera axes as open3d's (x right, y down, z forward)."""
    cy, sy, ct, st = math.cos(yaw), math.sin(yaw), math.cos(tilt), math.sin(tilt)
    forward = np.array([ct * cy, ct * sy, st])
    left = np.array([-sy, cy, 0.0])
    up = np.array([-st * cy, -st * sy, ct])
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2] = -left, -up, forward
    pose[:3, 3] = (float(gps[0]), float(gps[1]), height_m)
    return pose


class PointMap:
    """One episode's fused cloud and its grid. `integrate` adds a frame; the grid arrays are indexed [ix, iy]
    with `grid_cell(x, y)` (episode-frame metres)."""

    def __init__(self, config: MapConfig = MapConfig()):
        self.config = config
        self._o3d = _open3d()
        self.cloud = self._o3d.geometry.PointCloud()
        n = config.cells
        self.obstacle = np.zeros((n, n), dtype=bool)
        self.free = np.zeros((n, n), dtype=bool)
        self.frames = 0
        self._pending: list[np.ndarray] = []
        self._intrinsic: tuple[int, object] | None = None

    # -------------------------------------------------------------------------------------------- cells
    def grid_cell(self, x: float, y: float) -> tuple[int, int]:
        """The (ix, iy) cell holding episode-frame point (x, y), clipped to the grid."""
        ix, iy = self.cells_of(np.array([[x, y]]))
        return int(ix[0]), int(iy[0])

    def cells_of(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Cell indices of points [N, 2] (clipped to the grid)."""
        c = self.config
        idx = np.floor((np.asarray(xy, dtype=np.float64) + c.radius_m) / c.cell_m).astype(np.int64)
        idx = np.clip(idx, 0, c.cells - 1)
        return idx[:, 0], idx[:, 1]

    def cell_centre(self, ix: np.ndarray | int, iy: np.ndarray | int) -> np.ndarray:
        """Episode-frame (x, y) of cell centres."""
        c = self.config
        return np.stack([(np.asarray(ix) + 0.5) * c.cell_m - c.radius_m,
                         (np.asarray(iy) + 0.5) * c.cell_m - c.radius_m], axis=-1)

    @property
    def explored(self) -> np.ndarray:
        return self.free | self.obstacle

    # -------------------------------------------------------------------------------------------- fusion
    def _camera_intrinsic(self, width: int, height: int):
        if self._intrinsic is None or self._intrinsic[0] != (width, height):
            f = focal_px(width)
            # pixel (u, v) has its centre at u + 0.5: the principal point is the image centre minus half a pixel
            intr = self._o3d.camera.PinholeCameraIntrinsic(width, height, f, f, width / 2 - 0.5, height / 2 - 0.5)
            self._intrinsic = ((width, height), intr)
        return self._intrinsic[1]

    def frame_points(self, depth: np.ndarray, gps: tuple[float, float], yaw: float, tilt: float) -> np.ndarray:
        """The frame's back-projected points [N, 3] in the episode frame (open3d), without fusing them."""
        depth = np.ascontiguousarray(np.asarray(depth, dtype=np.float32).reshape(depth.shape[0], depth.shape[1]))
        if not np.all(np.isfinite(depth)):
            depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
        c = self.config
        extrinsic = np.linalg.inv(camera_to_episode(gps, yaw, tilt))
        cloud = self._o3d.geometry.PointCloud.create_from_depth_image(
            self._o3d.geometry.Image(depth), self._camera_intrinsic(depth.shape[1], depth.shape[0]), extrinsic,
            depth_scale=1.0, depth_trunc=c.depth_max_m - 1e-3, stride=c.pixel_stride)
        return np.asarray(cloud.points)

    def integrate(self, depth: np.ndarray, gps: tuple[float, float], yaw: float, tilt: float) -> np.ndarray:
        """Add one frame (depth [H, W] or [H, W, 1]) to the grid at once and to the fused cloud (every
        `fuse_every` frames, see `fused_cloud`); returns the frame's points [N, 3]."""
        c = self.config
        points = self.frame_points(depth, gps, yaw, tilt)
        if len(points):
            self._carve(points[::c.carve_stride], gps)
            band = (points[:, 2] >= c.obstacle_min_m) & (points[:, 2] <= c.obstacle_max_m)
            ix, iy = self.cells_of(points[band, :2])
            self.obstacle[ix, iy] = True
            self._pending.append(points)
        self.frames += 1
        if len(self._pending) >= c.fuse_every:
            self._fuse()
        return points

    def _fuse(self) -> None:
        if not self._pending:
            return
        o3d = self._o3d
        self.cloud += o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(self._pending)))
        self.cloud = self.cloud.voxel_down_sample(self.config.voxel_m)
        self._pending = []

    def fused_cloud(self):
        """The open3d cloud of every frame so far, voxel-down-sampled to `voxel_m`."""
        self._fuse()
        return self.cloud

    def _carve(self, points: np.ndarray, gps: tuple[float, float]) -> None:
        """Mark free the cells a ray crossed on its way to a hit at most `obstacle_max_m` high (up to a cell
        short of the hit, at most `carve_max_m`): such a ray ran inside the robot's height band (the camera is
        below its top), so nothing the robot could bump into stood in its way. Rays that hit higher (walls above
        the robot, the ceiling) carve nothing: something low could stand under them."""
        c = self.config
        low = points[:, 2] <= c.obstacle_max_m
        origin = np.array([float(gps[0]), float(gps[1])])
        delta = points[low, :2] - origin
        length = np.linalg.norm(delta, axis=1)
        samples = np.arange(c.cell_m / 2, c.carve_max_m, c.cell_m)
        inside = samples[None, :] <= np.minimum(length - c.cell_m, c.carve_max_m)[:, None]
        t = samples[None, :] / np.maximum(length[:, None], 1e-6)  # fraction of the way to the hit
        xy = origin + t[..., None] * delta[:, None, :]
        ix, iy = self.cells_of(xy[inside])
        self.free[ix, iy] = True

    def mark_free(self, x: float, y: float, radius_m: float) -> None:
        """Cells within `radius_m` of (x, y) are free (where the robot stands)."""
        self._disc(x, y, radius_m, self.free, True)

    def mark_obstacle(self, x: float, y: float, radius_m: float) -> None:
        """Cells within `radius_m` of (x, y) block (a refused move found something the camera missed)."""
        self._disc(x, y, radius_m, self.obstacle, True)

    def _disc(self, x: float, y: float, radius_m: float, target: np.ndarray, value: bool) -> None:
        c = self.config
        r = int(math.ceil(radius_m / c.cell_m))
        cx, cy = self.grid_cell(x, y)
        ii, jj = np.mgrid[cx - r:cx + r + 1, cy - r:cy + r + 1]
        centres = self.cell_centre(ii, jj)
        near = np.hypot(centres[..., 0] - x, centres[..., 1] - y) <= radius_m + c.cell_m / 2
        ok = near & (ii >= 0) & (ii < c.cells) & (jj >= 0) & (jj < c.cells)
        target[ii[ok], jj[ok]] = value

    # -------------------------------------------------------------------------------------------- files
    def write_ply(self, path: str | Path) -> Path:
        """The fused cloud as a .ply (open3d's writer), coloured by height."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        cloud = self._o3d.geometry.PointCloud(self.fused_cloud())
        pts = np.asarray(cloud.points)
        if len(pts):
            h = np.clip(pts[:, 2] / 2.6, 0, 1)[:, None]
            cloud.colors = self._o3d.utility.Vector3dVector(np.hstack([h, 0.4 * np.ones_like(h), 1 - h]))
        if not self._o3d.io.write_point_cloud(str(path), cloud):
            raise MapError(f"open3d could not write {path}")
        return path

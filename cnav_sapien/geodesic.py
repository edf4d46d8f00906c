"""Occupancy grid of a house and geodesic distance fields to each category's goal region.

The grid rasterises what the robot can hit: walls, and each object's mesh clipped to the robot's height band
(`BAND`), as the convex hull of the clipped triangles (a simplified hull: it never closes a doorway, since
objects are kept off doorways). Obstacles are inflated by the robot radius (a Euclidean distance transform);
the navigable set is the largest connected component of the rest. The *goal region* of a category is the
navigable cells within NAV.success_distance_m of the footprint of any of its instances; distances to it are
16-connected Dijkstra (scipy) on the navigable cells. Collision checks, the expert, the metrics and episode
generation all use this one module.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from matplotlib.path import Path as MplPath
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import ConvexHull, QhullError

from .constants import NAV
from .libraries import get_library
from .scenes.spec import ObjectSpec, SceneSpec

GEODESIC_VERSION = 2  # bump when distances or goal regions change
CELL_M = 0.05
BAND = NAV.body_band_m  # heights the robot's body occupies


def object_transform(obj: ObjectSpec) -> np.ndarray:
    c, s = math.cos(obj.yaw), math.sin(obj.yaw)
    t = np.eye(4)
    t[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag(obj.scale)
    t[:3, 3] = (obj.x, obj.y, obj.z)
    return t


@lru_cache(maxsize=512)
def _model_hulls(model_id: str, library: str) -> tuple[np.ndarray, np.ndarray]:
    """(band points, all points) of a model's mesh in its canonical frame: the xy points to hull."""
    mesh = get_library(library).mesh(model_id)
    tri = mesh.vertices[mesh.faces]  # [F, 3, 3]
    lo, hi = BAND
    pts = [tri[(tri[..., 2] >= lo) & (tri[..., 2] <= hi)][:, :2]]
    for a, b in ((0, 1), (1, 2), (2, 0)):
        pa, pb = tri[:, a], tri[:, b]
        dz = pb[:, 2] - pa[:, 2]
        for z0 in (lo, hi):
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (z0 - pa[:, 2]) / dz
            ok = (t >= 0) & (t <= 1) & np.isfinite(t)
            pts.append((pa[ok] + t[ok, None] * (pb[ok] - pa[ok]))[:, :2])
    band = np.concatenate(pts, axis=0)
    return band, mesh.vertices[:, :2].copy()


def _hull(points: np.ndarray) -> np.ndarray | None:
    if len(points) < 3:
        return None
    try:
        return points[ConvexHull(points).vertices]
    except QhullError:
        return None


def object_footprints(obj: ObjectSpec, library: str) -> tuple[np.ndarray | None, np.ndarray | None]:
    """World-frame hull polygons (band hull for collisions, full hull for goal regions)."""
    band, full = _model_hulls(obj.model_id, library)
    t = object_transform(obj)

    def to_world(p: np.ndarray) -> np.ndarray:
        return p @ t[:2, :2].T + t[:2, 3] if len(p) else p

    return _hull(to_world(band)), _hull(to_world(full))


@dataclass
class OccupancyGrid:
    """Rows are y, columns are x; cell (i, j) covers [x0 + j*cell, x0 + (j+1)*cell) x [y0 + i*cell, ...)."""

    x0: float
    y0: float
    cell: float
    obstacle: np.ndarray  # bool [H, W], raw (not inflated)
    navigable: np.ndarray  # bool [H, W], inflated by the robot radius, largest component only
    walls: np.ndarray  # bool [H, W], walls and the outside of the rooms (goal regions do not pass them)
    footprints: dict[str, np.ndarray] = field(default_factory=dict)  # category -> bool [H, W]

    @property
    def shape(self) -> tuple[int, int]:
        return self.obstacle.shape

    def to_cell(self, x: float, y: float) -> tuple[int, int]:
        return int(math.floor((y - self.y0) / self.cell)), int(math.floor((x - self.x0) / self.cell))

    def to_world(self, i: int, j: int) -> tuple[float, float]:
        return self.x0 + (j + 0.5) * self.cell, self.y0 + (i + 0.5) * self.cell

    def inside(self, i: int, j: int) -> bool:
        return 0 <= i < self.shape[0] and 0 <= j < self.shape[1]

    def is_navigable(self, x: float, y: float) -> bool:
        i, j = self.to_cell(x, y)
        return self.inside(i, j) and bool(self.navigable[i, j])

    def segment_free(self, x0: float, y0: float, x1: float, y1: float) -> bool:
        n = max(2, int(math.ceil(math.hypot(x1 - x0, y1 - y0) / (self.cell / 2))) + 1)
        return all(self.is_navigable(x0 + (x1 - x0) * k / (n - 1), y0 + (y1 - y0) * k / (n - 1)) for k in range(n))


def _rasterise_polygon(mask: np.ndarray, poly: np.ndarray, x0: float, y0: float, cell: float) -> None:
    xmin, ymin = poly.min(axis=0)
    xmax, ymax = poly.max(axis=0)
    j0, j1 = max(0, int((xmin - x0) / cell)), min(mask.shape[1], int((xmax - x0) / cell) + 2)
    i0, i1 = max(0, int((ymin - y0) / cell)), min(mask.shape[0], int((ymax - y0) / cell) + 2)
    if i0 >= i1 or j0 >= j1:
        return
    jj, ii = np.meshgrid(np.arange(j0, j1), np.arange(i0, i1))
    centres = np.stack([x0 + (jj + 0.5) * cell, y0 + (ii + 0.5) * cell], axis=-1).reshape(-1, 2)
    inside = MplPath(poly).contains_points(centres).reshape(ii.shape)
    mask[i0:i1, j0:j1] |= inside


def build_occupancy(spec: SceneSpec, cell: float = CELL_M, radius: float = NAV.robot_radius_m) -> OccupancyGrid:
    margin = 0.5
    x0, y0 = -margin, -margin
    w = int(math.ceil((spec.width + 2 * margin) / cell))
    h = int(math.ceil((spec.depth + 2 * margin) / cell))
    obstacle = np.zeros((h, w), dtype=bool)
    inside_house = np.zeros((h, w), dtype=bool)
    for room in spec.rooms:  # free space exists only inside rooms
        inside_house[int((room.y0 - y0) / cell):int(math.ceil((room.y1 - y0) / cell)),
                     int((room.x0 - x0) / cell):int(math.ceil((room.x1 - x0) / cell))] = True
    for wall in spec.walls:
        t = wall.thickness / 2
        poly = np.array([[min(wall.x0, wall.x1) - t, min(wall.y0, wall.y1) - t],
                         [max(wall.x0, wall.x1) + t, min(wall.y0, wall.y1) - t],
                         [max(wall.x0, wall.x1) + t, max(wall.y0, wall.y1) + t],
                         [min(wall.x0, wall.x1) - t, max(wall.y0, wall.y1) + t]])
        _rasterise_polygon(obstacle, poly, x0, y0, cell)
    obstacle |= ~inside_house
    walls = obstacle.copy()
    footprints: dict[str, np.ndarray] = {}
    for obj in spec.objects:
        band_hull, full_hull = object_footprints(obj, spec.library)
        if band_hull is not None:
            _rasterise_polygon(obstacle, band_hull, x0, y0, cell)
        if obj.is_goal_candidate and full_hull is not None:
            fp = footprints.setdefault(obj.category, np.zeros((h, w), dtype=bool))
            _rasterise_polygon(fp, full_hull, x0, y0, cell)
    clearance = ndimage.distance_transform_edt(~obstacle) * cell
    free = clearance > radius
    labels, n = ndimage.label(free, structure=np.ones((3, 3), dtype=bool))
    if n == 0:
        navigable = free
    else:
        sizes = ndimage.sum(free, labels, index=np.arange(1, n + 1))
        navigable = labels == (int(np.argmax(sizes)) + 1)
    return OccupancyGrid(x0, y0, cell, obstacle, navigable, walls, footprints)


# 16-connected moves (axis, diagonal, knight) and the cells each one passes through: knight moves cut the
# 8-connected grid's octile over-estimate of Euclidean length from up to 8 % to about 2 %.
MOVES: tuple[tuple[int, int, tuple[tuple[int, int], ...]], ...] = (
    (0, 1, ()), (1, 0, ()), (1, 1, ((0, 1), (1, 0))), (1, -1, ((0, -1), (1, 0))),
    (1, 2, ((0, 1), (1, 1))), (2, 1, ((1, 0), (1, 1))), (2, -1, ((1, 0), (1, -1))), (1, -2, ((0, -1), (1, -1))),
)


def _shifted(idx: np.ndarray, di: int, dj: int, span_i: slice, span_j: slice) -> np.ndarray:
    """idx[i + di, j + dj] for the (i, j) of the source window, -1 outside the grid."""
    h, w = idx.shape
    padded = np.full((h + 4, w + 4), -1, dtype=idx.dtype)
    padded[2:-2, 2:-2] = idx
    return padded[span_i.start + 2 + di:span_i.stop + 2 + di, span_j.start + 2 + dj:span_j.stop + 2 + dj]


def grid_graph(navigable: np.ndarray):
    """16-connected grid graph over navigable cells; a move exists only if the cells it crosses are free.

    Returns (csr graph with edge lengths in cells, cell -> node index, -1 off the graph). Also the frontier
    agent plans on its own map with it (`agents.frontier`)."""
    h, w = navigable.shape
    idx = np.full(navigable.shape, -1, dtype=np.int64)
    idx[navigable] = np.arange(int(navigable.sum()))
    rows, cols, weights = [], [], []
    full_i, full_j = slice(0, h), slice(0, w)
    for di, dj, via in MOVES:
        a = idx
        b = _shifted(idx, di, dj, full_i, full_j)
        ok = (a >= 0) & (b >= 0)
        for vi, vj in via:
            ok &= _shifted(idx, vi, vj, full_i, full_j) >= 0
        rows.append(a[ok])
        cols.append(b[ok])
        weights.append(np.full(int(ok.sum()), math.hypot(di, dj)))
    r, c, wgt = np.concatenate(rows), np.concatenate(cols), np.concatenate(weights)
    n = int(navigable.sum())
    graph = coo_matrix((np.concatenate([wgt, wgt]), (np.concatenate([r, c]), np.concatenate([c, r]))), shape=(n, n))
    return graph.tocsr(), idx


class GeodesicMap:
    """Geodesic distances (metres) to the goal region of each category of one house, computed lazily."""

    def __init__(self, grid: OccupancyGrid, success_distance: float = NAV.success_distance_m):
        self.grid = grid
        self.success_distance = success_distance
        self._graph, self._idx = grid_graph(grid.navigable)
        self._open_graph: tuple | None = None  # graph of all non-wall cells, for goal regions
        self._fields: dict[str, np.ndarray] = {}
        self._regions: dict[str, np.ndarray] = {}
        self._stop_regions: dict[tuple[str, float], np.ndarray] = {}
        self._stop_fields: dict[tuple[str, float], np.ndarray] = {}

    @classmethod
    def from_spec(cls, spec: SceneSpec) -> GeodesicMap:
        return cls(build_occupancy(spec))

    def categories(self) -> list[str]:
        return sorted(self.grid.footprints)

    def goal_region(self, category: str) -> np.ndarray:
        """Navigable cells within `success_distance` of a footprint of `category`, measured around walls
        (a bed behind a wall is not "within 1 m" of the next room)."""
        if category not in self._regions:
            fp = self.grid.footprints.get(category)
            if fp is None:
                self._regions[category] = np.zeros(self.grid.shape, dtype=bool)
            else:
                self._regions[category] = self._near(fp) & self.grid.navigable
        return self._regions[category]

    def stop_region(self, category: str, within: float) -> np.ndarray:
        """Navigable cells within `within` (<= success_distance) of a footprint of `category` that the
        agent can reach, measured like `goal_region`; the whole goal region where none is reachable (an
        object hemmed in by others), so the region where an expert stops is never empty when the goal is not."""
        key = (category, round(float(within), 4))
        if key not in self._stop_regions:
            fp = self.grid.footprints.get(category)
            region = self.goal_region(category)
            if fp is not None and within < self.success_distance:
                inner = self._near(fp, within) & region
                reachable = np.isfinite(self.distance_field(category)) & inner
                if reachable.any():
                    region = reachable
            self._stop_regions[key] = region
        return self._stop_regions[key]

    def stop_distance_field(self, category: str, within: float) -> np.ndarray:
        """float32 [H, W] geodesic metres to `stop_region(category, within)` (inf where unreachable)."""
        key = (category, round(float(within), 4))
        if key not in self._stop_fields:
            region = self.stop_region(category, within)
            fallback = region is self.goal_region(category)  # the same region: reuse its field, no second Dijkstra
            self._stop_fields[key] = self.distance_field(category) if fallback else self._field_to(region)
        return self._stop_fields[key]

    def _near(self, mask: np.ndarray, within: float | None = None) -> np.ndarray:
        within = self.success_distance if within is None else within
        if self._open_graph is None:
            self._open_graph = grid_graph(~self.grid.walls)
        graph, idx = self._open_graph
        sources = idx[mask & ~self.grid.walls]
        near = np.zeros(self.grid.shape, dtype=bool)
        if len(sources):
            d = dijkstra(graph, directed=False, indices=sources, min_only=True,
                         limit=within / self.grid.cell + 1e-6)
            near[~self.grid.walls] = np.isfinite(d)
        return near

    def distance_field(self, category: str) -> np.ndarray:
        """float32 [H, W] geodesic metres to the goal region; inf where unreachable or not navigable."""
        if category not in self._fields:
            self._fields[category] = self._field_to(self.goal_region(category))
        return self._fields[category]

    def _field_to(self, region: np.ndarray) -> np.ndarray:
        out = np.full(self.grid.shape, np.inf, dtype=np.float32)
        sources = self._idx[region]
        if len(sources):
            d = dijkstra(self._graph, directed=False, indices=sources, min_only=True)
            out[self.grid.navigable] = d.astype(np.float32) * self.grid.cell
        return out

    def point_distance_field(self, x: float, y: float) -> np.ndarray:
        """float32 [H, W] geodesic metres from the navigable cell under (x, y) (inf if not navigable)."""
        i, j = self.grid.to_cell(x, y)
        out = np.full(self.grid.shape, np.inf, dtype=np.float32)
        if self.grid.inside(i, j) and self.grid.navigable[i, j]:
            d = dijkstra(self._graph, directed=False, indices=int(self._idx[i, j]))
            out[self.grid.navigable] = d.astype(np.float32) * self.grid.cell
        return out

    def distance(self, category: str, x: float, y: float) -> float:
        i, j = self.grid.to_cell(x, y)
        if not self.grid.inside(i, j):
            return math.inf
        return float(self.distance_field(category)[i, j])

    def in_goal_region(self, category: str, x: float, y: float) -> bool:
        return self._holds(self.goal_region(category), x, y)

    def in_stop_region(self, category: str, within: float, x: float, y: float) -> bool:
        return self._holds(self.stop_region(category, within), x, y)

    def _holds(self, region: np.ndarray, x: float, y: float) -> bool:
        i, j = self.grid.to_cell(x, y)
        return self.grid.inside(i, j) and bool(region[i, j])

    def shortest_path(self, category: str, x: float, y: float) -> list[tuple[float, float]]:
        """Greedy descent of the distance field from (x, y): the cells of a shortest path, in world xy."""
        field_ = self.distance_field(category)
        i, j = self.grid.to_cell(x, y)
        if not self.grid.inside(i, j) or not np.isfinite(field_[i, j]):
            return []
        path = [self.grid.to_world(i, j)]
        for _ in range(field_.size):
            if field_[i, j] <= 0:
                break
            best = (field_[i, j], i, j)
            for di in (-1, 0, 1):
                for dj in (-1, 0, 1):
                    ni, nj = i + di, j + dj
                    if self.grid.inside(ni, nj) and field_[ni, nj] < best[0]:
                        best = (field_[ni, nj], ni, nj)
            if best[1:] == (i, j):
                break
            i, j = best[1], best[2]
            path.append(self.grid.to_world(i, j))
        return path


def remove_unreachable_objects(spec: SceneSpec) -> SceneSpec:
    """Drop goal objects whose goal region does not touch the main free space (and renumber ids)."""
    grid = build_occupancy(spec)
    geo = GeodesicMap(grid)
    keep = []
    for obj in spec.objects:
        if not obj.is_goal_candidate:
            keep.append(obj)
            continue
        _, full = object_footprints(obj, spec.library)
        if full is None:
            continue
        fp = np.zeros(grid.shape, dtype=bool)
        _rasterise_polygon(fp, full, grid.x0, grid.y0, grid.cell)
        if (geo._near(fp) & grid.navigable).any():
            keep.append(obj)
    for k, obj in enumerate(keep):
        obj.object_id = k
    spec.objects = keep
    return spec

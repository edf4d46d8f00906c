"""A zero-shot, map-based ObjectNav agent: frontier exploration on its own open3d map, and the frozen goal
detector to find the goal (the paper's VLFM row, with the detector's p(visible) where VLFM has image-text
similarity).

It learns nothing per stage, so it cannot forget: its row in the benchmark says how far imitation is from a
modular explorer on the same houses. Everything it uses is what a learned agent senses: depth, `gps` /
`compass`, the camera tilt and the frozen backbones' features (through the goal detector fitted beside them,
`agents.goal_cues`); never the simulator's geometry or geodesics.

One episode (`FrontierExplorer.step`, one call per action):
1. **Map.** Fuse the frame into the `PointMap` (open3d back-projection; obstacle / free / unknown grid).
2. **Goal evidence.** Where the detector gives the goal p(visible) >= `detect_threshold`, place the sighting:
   the image band it names (left to right), the frame's points in that band nearest the detector's distance,
   their median on the floor plan; add p to the evidence grid there. Cells in view also keep the highest
   p(visible) seen from them (the *value map*, VLFM's frontier score).
3. **Target.** With evidence >= `goal_evidence` somewhere: the reachable cell nearest that spot. Otherwise
   a frontier (traversable cells next to unknown ones, grouped): the one with the shortest path, less
   `value_weight_m` metres per unit of value (`scoring="detector"`), or the shortest path alone
   (`scoring="nearest"`).
4. **Plan and act.** Dijkstra on the agent's traversable cells (free, obstacles grown by `inflate_m`,
   `cnav_sapien.geodesic.grid_graph`), a waypoint `lookahead_m` along the path, turn toward it when it is more
   than `heading_tolerance_deg` off, else forward. A refused move marks an obstacle ahead.
5. **Stop** within `stop_distance_m` of the goal spot when the goal was seen in the last `confirm_steps`
   frames; otherwise turn toward the spot to look again, and drop it (the sighting was wrong) if the detector
   still does not see the goal. No frontier left and no goal: stop (nothing more to learn from the map).

An episode starts with a `scan_turns` x 30 degree look around, as the searching expert does on entering a room.

Examples:
    >>> import numpy as np
    >>> from cnav_sapien.constants import TURN_LEFT
    >>> explorer = FrontierExplorer()
    >>> depth = np.full((128, 128, 1), 3.0, dtype=np.float32)
    >>> explorer.step(depth, gps=(0.0, 0.0), yaw=0.0, tilt=0.0) == TURN_LEFT   # the first look around
    True
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.sparse.csgraph import dijkstra

from cnav_sapien.constants import MOVE_FORWARD, NAV, STOP, TURN_LEFT, TURN_RIGHT
from cnav_sapien.geodesic import grid_graph
from cnav_sapien.geometry import wrap_angle

from .point_map import MapConfig, MapError, PointMap, camera_to_episode, focal_px

BLOCKED_EPS_M = 1e-3
"""a forward move that changed gps by less than this was refused (moves are exactly 0.25 m); also the
forward-until-blocked baseline's test (`agents.baselines`)"""
FRONTIER_SCORINGS = ("nearest", "detector")


@dataclass(frozen=True)
class FrontierConfig:
    """The agent's constants (see the module docstring for where each acts)."""

    scan_turns: int = 12
    """turns of 30 degrees at the start of an episode (12: a full look around)"""
    inflate_m: float = 0.25
    """obstacles grown by this for planning: the robot's radius (0.18 m) and a margin for the 10 cm cells"""
    tight_inflate_m: float = 0.1
    """the inflation tried when no frontier is reachable at `inflate_m` (the env's collision check is exact, so a
    path that brushes an obstacle may still be walkable), before the agent gives up"""
    min_frontier_cells: int = 3
    """smaller frontier groups are noise (a cell the depth missed), not a way into unknown space"""
    frontier_reached_m: float = 0.4
    """frontier cells this close to the agent are not targets (they clear as it turns or moves on); the ones
    still there when it reaches the frontier it chose are dropped (what lies past them cannot be seen)"""
    lookahead_m: float = 0.5
    """the waypoint followed: this far along the planned path (two moves)"""
    heading_tolerance_deg: float = 20.0
    """move forward when the waypoint is at most this far off the heading (under a 30 degree turn)"""
    detect_threshold: float = 0.8
    """the goal detector's p(visible) from which a frame counts as a sighting of the goal: on the probe's
    validation frames (unseen houses, seen furniture models) a frame at >= 0.8 shows the goal within 4 m for
    75-87 % of frames of five of the six HM3D categories, at >= 0.5 for 41-77 % (docs/evaluation.md)"""
    goal_evidence: float = 1.6
    """summed p(visible) of sightings at one spot (within `goal_radius_m`) before the agent goes there: two
    confident frames, so that one wrong frame does not end the episode"""
    goal_radius_m: float = 0.5
    """sightings this close count toward the same spot"""
    sighting_window_m: float = 1.0
    """points of the named band within this of the detector's distance place the sighting"""
    stop_distance_m: float = 0.8
    """stop this close to the goal spot (a point on the object: success is within 1.0 m of it)"""
    confirm_steps: int = 3
    """a stop needs a sighting within this many frames; otherwise look again"""
    confirm_turns: int = 3
    """turns spent looking for the goal at its spot before the spot is dropped"""
    scoring: str = "detector"
    """frontier choice: nearest (shortest path) or detector (path less value_weight_m x value)"""
    value_weight_m: float = 4.0
    """metres of path a frontier's value (max p(visible) seen there, 0..1) is worth"""

    def __post_init__(self) -> None:
        if self.scoring not in FRONTIER_SCORINGS:
            raise MapError(f"FrontierConfig.scoring must be one of {', '.join(FRONTIER_SCORINGS)}, got "
                           f"{self.scoring!r}")
        for name in ("inflate_m", "tight_inflate_m", "lookahead_m", "goal_radius_m", "stop_distance_m",
                     "sighting_window_m", "frontier_reached_m"):
            if not float(getattr(self, name)) > 0:
                raise MapError(f"FrontierConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 < self.detect_threshold < 1.0:
            raise MapError(f"FrontierConfig.detect_threshold must be in (0, 1), got {self.detect_threshold}")
        for name in ("scan_turns", "min_frontier_cells", "confirm_steps", "confirm_turns"):
            if int(getattr(self, name)) < 0:
                raise MapError(f"FrontierConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.value_weight_m < 0 or self.goal_evidence <= 0:
            raise MapError("FrontierConfig.value_weight_m must be >= 0 and goal_evidence > 0")


@dataclass
class GoalCue:
    """The detector's answer for the goal category in one frame: p(visible), distance (m), p(band) per band."""

    visible: float
    distance_m: float
    bands: Sequence[float]

    @classmethod
    def from_cue_vector(cls, row) -> GoalCue:
        """One row (a tensor or an array) of `GoalDetector.cue_vector`: p(visible), distance / DISTANCE_SCALE,
        p(band)...; the distance scaled in the row's own precision."""
        from .goal_cues import DISTANCE_SCALE

        return cls(float(row[0]), float(row[1] * DISTANCE_SCALE), [float(v) for v in row[2:]])


@dataclass
class _Plan:
    dist: np.ndarray  # path length (cells) from the agent to each cell of the window, inf where unreachable
    pred: np.ndarray  # Dijkstra predecessors (node ids), -9999 at the source / unreachable
    idx: np.ndarray  # window cell -> node id (-1: not traversable)
    origin: tuple[int, int]  # window offset in the grid
    traversable: np.ndarray  # window mask


class FrontierExplorer:
    """One episode of the frontier agent (see the module docstring). `step` takes the observations of a frame
    and returns the action; the map, path, frontiers and goal spot stay readable for pictures and tests."""

    def __init__(self, config: FrontierConfig = FrontierConfig(), map_config: MapConfig | None = None):
        self.config = config
        self.map = PointMap(map_config or MapConfig())
        n = self.map.config.cells
        self.evidence = np.zeros((n, n), dtype=np.float32)
        self.value = np.zeros((n, n), dtype=np.float32)
        self.t = 0
        self.path: list[tuple[float, float]] = []  # the agent's positions
        self.goal: tuple[float, float] | None = None  # the goal spot being approached
        self.frontiers: list[tuple[int, int]] = []  # frontier cells of the last step
        self.dropped = np.zeros((n, n), dtype=bool)  # frontier cells given up on
        self.outcome = "running"  # why the agent stopped: "goal", "no_frontier"
        self._last_gps: tuple[float, float] | None = None
        self._last_action: int | None = None
        self._frame: tuple | None = None  # the last observed frame: cue, points, width, position, yaw, tilt
        self._last_sighting = -10 ** 9
        self._looking = 0
        self._target: tuple[float, float] | None = None  # the frontier cell chosen last step (episode frame)

    # ------------------------------------------------------------------------------------------------ step
    def step(self, depth: np.ndarray, gps: Sequence[float], yaw: float, tilt: float,
             cue: GoalCue | None = None) -> int:
        """The action for this frame (one of the env's discrete actions)."""
        self.observe(depth, gps, yaw, tilt, cue)
        action = self._decide(float(gps[0]), float(gps[1]), yaw)
        self.end_step(action)
        return action

    def observe(self, depth: np.ndarray, gps: Sequence[float], yaw: float, tilt: float,
                cue: GoalCue | None = None) -> None:
        """Fuse one frame into the map and the goal evidence without choosing an action (what `step` does
        first; `agents.stop_walk` calls it on the frames of a learned policy). Call `end_step` with the action
        executed after it, so that a refused forward move is seen at the next frame."""
        x, y = float(gps[0]), float(gps[1])
        if self._blocked(x, y):
            ahead = NAV.forward_step_m + NAV.robot_radius_m / 2
            self.map.mark_obstacle(x + ahead * math.cos(yaw), y + ahead * math.sin(yaw), 0.1)
        depth = np.asarray(depth, dtype=np.float32).reshape(depth.shape[0], depth.shape[1])
        points = self.map.integrate(depth, (x, y), yaw, tilt)
        self.map.mark_free(x, y, NAV.robot_radius_m)
        self.path.append((x, y))
        self._last_gps = (x, y)
        self._frame = (cue, points, depth.shape[1], (x, y), yaw, tilt)
        if cue is not None:
            self._observe_goal(cue, points, depth.shape[1], (x, y), yaw, tilt)

    def end_step(self, action: int) -> None:
        """The action executed after the last `observe` (the agent's own or another's)."""
        self._last_action = int(action)
        self.t += 1

    def sighting_spot(self) -> tuple[float, float] | None:
        """Where the last observed frame's goal cue puts the goal on the floor plan (`_place_sighting`: the
        named band's points near the detector's distance), whatever its p(visible); None without a cue."""
        if self._frame is None or self._frame[0] is None:
            return None
        return self._place_sighting(*self._frame)

    def walk_action(self, spot: tuple[float, float], within_m: float, x: float, y: float, yaw: float
                    ) -> int | None:
        """The next move on the path to the reachable cell within `within_m` of `spot` nearest by path
        (obstacles grown by `inflate_m`, then `tight_inflate_m` if nothing is reachable), or None when no
        such cell is reachable on the map."""
        found = self._reachable(x, y, lambda plan: self._cells_near(plan, spot, within_m))
        return None if found is None else self._follow(*found, x, y, yaw)

    def _reachable(self, x: float, y: float, choose: Callable[[_Plan], tuple[int, int] | None],
                   plan: _Plan | None = None) -> tuple[_Plan, tuple[int, int]] | None:
        """(plan, target) at the first inflation where `choose(plan)` finds a target: `inflate_m`, then
        `tight_inflate_m` (a doorway narrowed by a few noisy cells, or a refused move, can close the map at full
        inflation); None when neither does. `plan`: the full-inflation plan when the caller made it already."""
        c = self.config
        plan = self._plan(x, y) if plan is None else plan
        target = choose(plan)
        if target is None and c.tight_inflate_m < c.inflate_m:
            plan = self._plan(x, y, c.tight_inflate_m)
            target = choose(plan)
        return None if target is None else (plan, target)

    def _blocked(self, x: float, y: float) -> bool:
        return (self._last_action == MOVE_FORWARD and self._last_gps is not None
                and math.hypot(x - self._last_gps[0], y - self._last_gps[1]) < BLOCKED_EPS_M)

    def _observe_goal(self, cue: GoalCue, points: np.ndarray, width: int, xy: tuple[float, float], yaw: float,
                      tilt: float) -> None:
        """Value map and sightings of the goal (see the module docstring, step 2)."""
        c = self.config
        if len(points):
            ix, iy = self.map.cells_of(points[points[:, 2] <= NAV.robot_height_m, :2])
            self.value[ix, iy] = np.maximum(self.value[ix, iy], float(cue.visible))
        if cue.visible < c.detect_threshold:
            return
        self._last_sighting = self.t
        spot = self._place_sighting(cue, points, width, xy, yaw, tilt)
        gx, gy = self.map.grid_cell(*spot)
        r = int(math.ceil(c.goal_radius_m / self.map.config.cell_m))
        ii, jj = np.mgrid[gx - r:gx + r + 1, gy - r:gy + r + 1]
        ok = (ii >= 0) & (jj >= 0) & (ii < self.evidence.shape[0]) & (jj < self.evidence.shape[1])
        near = np.hypot(ii - gx, jj - gy) <= r
        self.evidence[ii[ok & near], jj[ok & near]] += float(cue.visible)

    def _place_sighting(self, cue: GoalCue, points: np.ndarray, width: int, xy: tuple[float, float], yaw: float,
                        tilt: float) -> tuple[float, float]:
        """Floor-plan position of a sighting: the median of the band's points near the detector's distance, or
        the detector's distance along the band's bearing when none is."""
        bands = np.asarray(cue.bands, dtype=np.float64)
        band = int(np.argmax(bands)) if bands.size else 0
        n_bands = max(int(bands.size), 1)
        if len(points):
            pose = camera_to_episode(xy, yaw, tilt)
            cam = (points - pose[:3, 3]) @ pose[:3, :3]  # camera frame (x right, z forward)
            u = focal_px(width) * cam[:, 0] / np.maximum(cam[:, 2], 1e-6) + width / 2
            in_band = (u >= band * width / n_bands) & (u < (band + 1) * width / n_bands)
            planar = np.hypot(points[:, 0] - xy[0], points[:, 1] - xy[1])
            near = in_band & (np.abs(planar - cue.distance_m) <= self.config.sighting_window_m)
            near &= points[:, 2] <= NAV.robot_height_m + 0.5
            if near.any():
                return float(np.median(points[near, 0])), float(np.median(points[near, 1]))
        half = math.radians(NAV.hfov_deg) / 2
        bearing = yaw + half - (band + 0.5) * (2 * half / n_bands)  # band 0 is the left of the image
        return xy[0] + cue.distance_m * math.cos(bearing), xy[1] + cue.distance_m * math.sin(bearing)

    # ------------------------------------------------------------------------------------------------ decide
    def _decide(self, x: float, y: float, yaw: float) -> int:
        c = self.config
        if self.t < c.scan_turns:
            return TURN_LEFT
        plan = self._plan(x, y)
        goal = self._goal_spot()
        if goal is not None:
            action = self._approach(goal, plan, x, y, yaw)
            if action is not None:
                return action
        self._looking = 0
        found = self._reachable(x, y, lambda p: self._frontier_target(p, x, y), plan)
        if found is None:
            self.outcome = "no_frontier"
            return STOP
        return self._follow(*found, x, y, yaw)

    def _goal_spot(self) -> tuple[float, float] | None:
        best = np.unravel_index(int(np.argmax(self.evidence)), self.evidence.shape)
        if self.evidence[best] < self.config.goal_evidence:
            return None
        return tuple(self.map.cell_centre(best[0], best[1]).tolist())

    def _drop_goal(self, goal: tuple[float, float]) -> None:
        gx, gy = self.map.grid_cell(*goal)
        r = int(math.ceil(2 * self.config.goal_radius_m / self.map.config.cell_m))
        self.evidence[max(gx - r, 0):gx + r + 1, max(gy - r, 0):gy + r + 1] = 0.0
        self._looking = 0

    def _approach(self, goal: tuple[float, float], plan: _Plan, x: float, y: float, yaw: float) -> int | None:
        """The action toward the goal spot, STOP there, or None when the spot was dropped."""
        c = self.config
        self.goal = goal
        if math.hypot(goal[0] - x, goal[1] - y) <= c.stop_distance_m:
            if self.t - self._last_sighting <= c.confirm_steps:
                self.outcome = "goal"
                return STOP
            if self._looking < c.confirm_turns:
                self._looking += 1
                return self._turn_toward(math.atan2(goal[1] - y, goal[0] - x), yaw, always=True)
            self._drop_goal(goal)
            return None
        cells = self._cells_near(plan, goal, c.stop_distance_m)
        if cells is None:
            self._drop_goal(goal)  # no reachable cell near it: a sighting through a wall or a window
            return None
        return self._follow(plan, cells, x, y, yaw)

    def _frontier_target(self, plan: _Plan, x: float, y: float) -> tuple[int, int] | None:
        """The window cell of the chosen frontier group (the group's reachable cell nearest by path)."""
        c = self.config
        trav, (ox, oy) = plan.traversable, plan.origin
        known = self.map.explored[ox:ox + trav.shape[0], oy:oy + trav.shape[1]]
        unknown = ~known
        touches = ndimage.binary_dilation(unknown, structure=np.ones((3, 3), bool), border_value=1)
        frontier = trav & touches & np.isfinite(plan.dist)
        frontier &= ~self.dropped[ox:ox + trav.shape[0], oy:oy + trav.shape[1]]
        h, w = trav.shape
        centres = self.map.cell_centre(*np.mgrid[ox:ox + h, oy:oy + w])
        close = np.hypot(centres[..., 0] - x, centres[..., 1] - y) <= c.frontier_reached_m
        if self._target is not None and math.hypot(self._target[0] - x, self._target[1] - y) <= c.frontier_reached_m:
            # arrived at the frontier chosen last step and it is still one: what lies past it cannot be seen
            self.dropped[ox:ox + h, oy:oy + w] |= frontier & close
            frontier &= ~close
        self._target = None
        self.frontiers = [(int(i) + ox, int(j) + oy) for i, j in zip(*np.nonzero(frontier), strict=True)]
        labels, count = ndimage.label(frontier, structure=np.ones((3, 3), bool))
        best, best_score = None, math.inf
        cell_m = self.map.config.cell_m
        for group in range(1, count + 1):
            ii, jj = np.nonzero((labels == group) & ~close)  # cells under the agent clear as it turns or moves
            if (labels == group).sum() < c.min_frontier_cells or not len(ii):
                continue
            k = int(np.argmin(plan.dist[ii, jj]))
            i, j = int(ii[k]), int(jj[k])
            score = plan.dist[i, j] * cell_m
            if c.scoring == "detector":
                score -= c.value_weight_m * float(self.value[ii + ox, jj + oy].max())
            if score < best_score:
                best, best_score = (i, j), score
        if best is not None:
            self._target = tuple(self.map.cell_centre(best[0] + ox, best[1] + oy).tolist())
        return best

    # ------------------------------------------------------------------------------------------------ plan
    def _plan(self, x: float, y: float, inflate_m: float | None = None) -> _Plan:
        """Dijkstra from the agent over its traversable cells (obstacles grown by `inflate_m`, default the
        config's), in the window of known cells (+ a margin)."""
        inflate_m = self.config.inflate_m if inflate_m is None else inflate_m
        m = self.map
        known = m.explored
        ii, jj = np.nonzero(known)
        margin = 3
        n = known.shape[0]
        ax, ay = m.grid_cell(x, y)
        lo_i, hi_i = max(min(ii.min(), ax) - margin, 0), min(max(ii.max(), ax) + margin + 1, n)
        lo_j, hi_j = max(min(jj.min(), ay) - margin, 0), min(max(jj.max(), ay) + margin + 1, n)
        free = m.free[lo_i:hi_i, lo_j:hi_j] & ~m.obstacle[lo_i:hi_i, lo_j:hi_j]
        r = inflate_m / m.config.cell_m
        k = int(math.ceil(r))
        disc = np.hypot(*np.mgrid[-k:k + 1, -k:k + 1]) <= r
        blocked = ndimage.binary_dilation(m.obstacle[lo_i:hi_i, lo_j:hi_j], structure=disc)
        traversable = free & ~blocked
        si, sj = ax - lo_i, ay - lo_j
        # the agent stands there, whatever the map says, and may start (or be pushed) closer to an obstacle than
        # the inflation: open the free cells around it so that it can plan its way out
        reach = int(math.ceil((inflate_m + m.config.cell_m) / m.config.cell_m))
        near = np.zeros_like(traversable)
        near[max(si - reach, 0):si + reach + 1, max(sj - reach, 0):sj + reach + 1] = True
        traversable |= near & free
        traversable[si, sj] = True
        graph, idx = grid_graph(traversable)
        dist_nodes, pred = dijkstra(graph, indices=int(idx[si, sj]), return_predecessors=True)
        dist = np.full(traversable.shape, np.inf)
        dist[traversable] = dist_nodes[idx[traversable]]
        return _Plan(dist=dist, pred=pred, idx=idx, origin=(lo_i, lo_j), traversable=traversable)

    def _cells_near(self, plan: _Plan, spot: tuple[float, float], radius_m: float) -> tuple[int, int] | None:
        """The reachable window cell within `radius_m` of `spot` with the shortest path, or None."""
        ox, oy = plan.origin
        h, w = plan.dist.shape
        centres = self.map.cell_centre(*np.mgrid[ox:ox + h, oy:oy + w])
        near = np.hypot(centres[..., 0] - spot[0], centres[..., 1] - spot[1]) <= radius_m
        reachable = near & np.isfinite(plan.dist)
        if not reachable.any():
            return None
        masked = np.where(reachable, plan.dist, np.inf)
        i, j = np.unravel_index(int(np.argmin(masked)), masked.shape)
        return int(i), int(j)

    def _follow(self, plan: _Plan, target: tuple[int, int], x: float, y: float, yaw: float) -> int:
        """Turn toward, or move to, the waypoint `lookahead_m` along the path to window cell `target`."""
        cells = [target]
        node = int(plan.idx[target])
        inverse = np.argwhere(plan.idx >= 0)
        while node >= 0:
            node = int(plan.pred[node])
            if node < 0:
                break
            cells.append(tuple(inverse[node]))
        cells.reverse()  # agent -> target
        ox, oy = plan.origin
        waypoint = self.map.cell_centre(cells[-1][0] + ox, cells[-1][1] + oy)
        for i, j in cells:
            centre = self.map.cell_centre(i + ox, j + oy)
            if math.hypot(centre[0] - x, centre[1] - y) >= self.config.lookahead_m:
                waypoint = centre
                break
        return self._turn_toward(math.atan2(waypoint[1] - y, waypoint[0] - x), yaw)

    def _turn_toward(self, bearing: float, yaw: float, always: bool = False) -> int:
        error = wrap_angle(bearing - yaw)
        if not always and abs(error) <= math.radians(self.config.heading_tolerance_deg):
            return MOVE_FORWARD
        return TURN_LEFT if error > 0 else TURN_RIGHT

    # ------------------------------------------------------------------------------------------------ files
    def write_pictures(self, folder: str | Path, name: str, title: str = "") -> list[Path]:
        """`<name>.ply` (the fused cloud, open3d's writer) and `<name>.png` (grid, frontiers, path, goal)."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        ply = self.map.write_ply(folder / f"{name}.ply")
        m = self.map
        known = m.explored
        ii, jj = np.nonzero(known)
        if len(ii):
            lo_i, hi_i, lo_j, hi_j = ii.min() - 5, ii.max() + 6, jj.min() - 5, jj.max() + 6
        else:
            lo_i, hi_i, lo_j, hi_j = 0, m.config.cells, 0, m.config.cells
        lo_i, lo_j = max(lo_i, 0), max(lo_j, 0)
        img = np.full((hi_i - lo_i, hi_j - lo_j, 3), 0.55)
        img[m.free[lo_i:hi_i, lo_j:hi_j]] = (1.0, 1.0, 1.0)
        img[m.obstacle[lo_i:hi_i, lo_j:hi_j]] = (0.15, 0.15, 0.15)
        for i, j in self.frontiers:
            if lo_i <= i < hi_i and lo_j <= j < hi_j:
                img[i - lo_i, j - lo_j] = (0.1, 0.6, 1.0)
        fig, ax = plt.subplots(figsize=(5, 5), dpi=100)
        # rows = x (forward), columns = y (left): show x up and y to the left
        ax.imshow(np.flip(img, axis=(0, 1)), interpolation="nearest")
        cell = m.config.cell_m

        def to_px(x: float, y: float) -> tuple[float, float]:
            i = (x + m.config.radius_m) / cell - 0.5 - lo_i
            j = (y + m.config.radius_m) / cell - 0.5 - lo_j
            return (hi_j - lo_j - 1) - j, (hi_i - lo_i - 1) - i

        if self.path:
            px = [to_px(x, y) for x, y in self.path]
            ax.plot([p[0] for p in px], [p[1] for p in px], "-", color="tab:orange", lw=1.5, label="path")
            ax.plot(*px[0], "o", color="tab:green", label="start")
        if self.goal is not None:
            ax.plot(*to_px(*self.goal), "*", color="tab:red", ms=14, label="goal spot")
        ax.set_title(title or name, fontsize=9)
        ax.legend(loc="lower right", fontsize=7)
        ax.set_xticks([])
        ax.set_yticks([])
        png = folder / f"{name}.png"
        fig.tight_layout()
        fig.savefig(png)
        plt.close(fig)
        return [ply, png]

"""Shortest-path expert: plans the action sequence on the geodesic field, like Habitat's ShortestPathFollower.

With exact actuation the effect of every action is known, so the expert runs a weighted A* search over
poses reachable with move_forward / turn_left / turn_right (states hashed on 5 cm and 30 deg), with the
geodesic distance field as its heuristic and the number of actions as cost; a refused (colliding) forward
move is never planned. It walks into the *stop region* (navigable cells within `NAV.expert_stop_distance_m`
= 0.5 m of the goal's footprint, the whole 1.0 m success region where those cannot be reached), turns to
face the nearest instance of the goal category, levels the camera and issues `stop`: stopping half a metre
inside the success region rather than on its edge gives the stops a policy imitates a margin. The plan is
followed while the agent is where the plan says; anywhere else (after a noisy action) it replans, so
DART-style noise (`noise`: probability of a random movement action) is recovered from. A plan is
consistent, so there is no left-right thrashing.

`SearchExpert` (`expert="search"`) acts like a person who does not know where the goal is: it looks around,
walks from room to room and looks around in each, and only once an instance of the goal category has come
into view (within `SEARCH.see_range_m`, inside the field of view, no wall between) walks the shortest path
to it. Why: a shortest-path expert beelines to objects it cannot see, which no policy can imitate from its
observations (Habitat-Web: behaviour cloning on shortest paths reaches a fraction of the SR of searching
human demonstrations, the data the paper trains on).
"""

from __future__ import annotations

import heapq
import math

import numpy as np

from .constants import LOOK_DOWN, LOOK_UP, MOVE_FORWARD, NAV, SEARCH, STOP, TURN_LEFT, TURN_RIGHT
from .geometry import wrap_angle as _wrap
from .scenes.cache import House

EXPERT_VERSION = 2  # bump when either expert's actions change (2: stops 0.5 m inside the success region)
EXPERTS = ("shortest", "search")  # the kinds `make_expert` builds; demonstrations record which one acted


def _same_pose(here: tuple[float, float, float], expected: tuple[float, float, float] | None) -> bool:
    """Whether the agent is where the plan said it would be (so the plan still holds)."""
    return expected is not None and all(abs(a - b) < 1e-6 for a, b in zip(here, expected, strict=True))


class DartActing:
    """What both experts share: `act` is `optimal_action`, or with probability `noise` a random movement
    action (never `stop`, DART-style); the expert replans from wherever that leads (its plan follows poses)."""

    noise: float
    rng: np.random.Generator
    _expected: tuple[float, float, float] | None

    def optimal_action(self, pose: tuple[float, float, float, float]) -> int:
        raise NotImplementedError

    def act(self, pose: tuple[float, float, float, float]) -> int:
        action = self.optimal_action(pose)
        if self.noise > 0 and action != STOP and self.rng.random() < self.noise:
            self._expected = None
            return int(self.rng.choice([MOVE_FORWARD, TURN_LEFT, TURN_RIGHT]))
        return action


class ShortestPathExpert(DartActing):
    """Expert for one episode: `act((x, y, yaw, tilt)) -> action id`."""

    def __init__(self, house: House, category: str, *, noise: float = 0.0, seed: int = 0,
                 face_tolerance_deg: float = 20.0, heuristic_weight: float = 1.5, max_expansions: int = 60_000,
                 stop_distance_m: float = NAV.expert_stop_distance_m):
        self.house, self.category = house, category
        self.stop_distance = stop_distance_m
        self.noise = noise
        self.rng = np.random.default_rng(seed)
        self.face_tolerance = math.radians(face_tolerance_deg)
        self.turn = math.radians(NAV.turn_angle_deg)
        self.weight = heuristic_weight
        self.max_expansions = max_expansions
        self._plan: list[int] = []
        self._expected: tuple[float, float, float] | None = None
        self.targets = np.array([(o.x, o.y) for o in house.spec.objects_of(category)], dtype=np.float64)
        if len(self.targets) == 0:
            raise ValueError(f"house {house.spec.seed} has no {category!r}")

    def reset(self) -> None:
        self._plan, self._expected = [], None

    # ------------------------------------------------------------------ motion model
    def next_pose(self, x: float, y: float, yaw: float, a: int) -> tuple[float, float, float]:
        """Where movement action `a` takes (x, y, yaw): the env's exact motion model, collisions refused."""
        if a == MOVE_FORWARD:
            nx, ny = x + NAV.forward_step_m * math.cos(yaw), y + NAV.forward_step_m * math.sin(yaw)
            if self.house.geo.grid.segment_free(x, y, nx, ny):
                return nx, ny, yaw
            return x, y, yaw
        if a == TURN_LEFT:
            return x, y, _wrap(yaw + self.turn)
        if a == TURN_RIGHT:
            return x, y, _wrap(yaw - self.turn)
        return x, y, yaw

    def _facing_actions(self, x: float, y: float, yaw: float) -> list[int]:
        d = np.hypot(self.targets[:, 0] - x, self.targets[:, 1] - y)
        tx, ty = self.targets[int(np.argmin(d))]
        err = _wrap(math.atan2(ty - y, tx - x) - yaw)
        if np.min(d) < 0.3 or abs(err) <= self.face_tolerance:
            return []
        n = int(round(abs(err) / self.turn))
        return [TURN_LEFT if err > 0 else TURN_RIGHT] * n

    def plan(self, x: float, y: float, yaw: float) -> list[int]:
        """Movement actions that bring (x, y, yaw) into the stop region, then the facing turns."""
        field = self.house.geo.stop_distance_field(self.category, self.stop_distance)
        found = self.search_poses(x, y, yaw, field, self._in_stop_region)
        if found is None:
            return []
        actions, (gx, gy, gyaw) = found
        return actions + self._facing_actions(gx, gy, gyaw)

    def search_poses(self, x: float, y: float, yaw: float, field: np.ndarray,
                     arrived) -> tuple[list[int], tuple[float, float, float]] | None:
        """Weighted A* over poses: the fewest movement actions from (x, y, yaw) to a pose where
        `arrived(x, y)` holds, with the geodesic `field` (metres to the target) as heuristic; None if the
        target is not reached within `max_expansions`."""
        geo = self.house.geo
        scale = 1.0 / NAV.forward_step_m

        def key(px: float, py: float, pyaw: float) -> tuple[int, int, int]:
            return round(px / 0.05), round(py / 0.05), round(_wrap(pyaw) / self.turn) % 12

        def h(px: float, py: float) -> float:
            i, j = geo.grid.to_cell(px, py)
            return float(field[i, j]) * scale if geo.grid.inside(i, j) else math.inf

        start = (x, y, yaw)
        frontier = [(self.weight * h(x, y), 0, 0, start)]
        parents: dict[tuple, tuple | None] = {key(*start): None}
        poses = {key(*start): start}
        counter, expansions, goal_key = 1, 0, None
        while frontier and expansions < self.max_expansions:
            _, g, _, pose = heapq.heappop(frontier)
            k = key(*pose)
            if arrived(pose[0], pose[1]):
                goal_key = k
                break
            expansions += 1
            for a in (MOVE_FORWARD, TURN_LEFT, TURN_RIGHT):
                nxt = self.next_pose(*pose, a)
                nk = key(*nxt)
                if nk in parents or (a == MOVE_FORWARD and nxt[:2] == pose[:2]):
                    continue
                hn = h(nxt[0], nxt[1])
                if not math.isfinite(hn):
                    continue
                parents[nk] = (k, a)
                poses[nk] = nxt
                heapq.heappush(frontier, (g + 1 + self.weight * hn, g + 1, counter, nxt))
                counter += 1
        if goal_key is None:
            return None
        actions, k = [], goal_key
        while parents[k] is not None:
            k, a = parents[k]
            actions.append(a)
        actions.reverse()
        return actions, poses[goal_key]

    def _in_stop_region(self, x: float, y: float) -> bool:
        return self.house.geo.in_stop_region(self.category, self.stop_distance, x, y)

    # ------------------------------------------------------------------ acting
    def optimal_action(self, pose: tuple[float, float, float, float]) -> int:
        x, y, yaw, tilt = pose
        if abs(tilt) > 1e-3:  # level the camera first
            return LOOK_DOWN if tilt > 0 else LOOK_UP
        here = (x, y, yaw)
        on_plan = _same_pose(here, self._expected)
        if not on_plan:
            if self._in_stop_region(x, y):
                self._plan = self._facing_actions(x, y, yaw)
            else:
                self._plan = self.plan(x, y, yaw)
                if not self._plan and self.house.geo.in_goal_region(self.category, x, y):
                    self._plan = self._facing_actions(x, y, yaw)  # no way further in: stop where it is
                elif not self._plan:  # unreachable from here: fall back to turning in place
                    self._expected = None
                    return TURN_LEFT
        if not self._plan:
            self._expected = None
            return STOP
        action = self._plan.pop(0)
        self._expected = self.next_pose(x, y, yaw, action)
        return action


class SearchExpert(DartActing):
    """Expert for one episode that searches before it knows where the goal is: `act(pose) -> action id`.

    Searching: look around where it starts (turn left through `SEARCH.scan_deg`), then repeatedly walk to
    the waypoint of the geodesically nearest room not yet looked around in (the navigable cell nearest the
    room's centre) and look around there. As soon as an instance of the goal category is seen it hands
    over to a `ShortestPathExpert`, which walks to the nearest instance and stops. If every room was looked
    around in without seeing one (an instance hidden behind furniture), it hands over too. All state is
    derived from the poses it is shown, so asking twice at the same pose gives the same action.
    """

    def __init__(self, house: House, category: str, *, noise: float = 0.0, seed: int = 0,
                 see_range_m: float = SEARCH.see_range_m, fov_margin_deg: float = SEARCH.fov_margin_deg,
                 scan_deg: float = SEARCH.scan_deg, waypoint_tolerance_m: float = SEARCH.waypoint_tolerance_m):
        self.house, self.category = house, category
        self.finder = ShortestPathExpert(house, category)
        self.noise = noise
        self.rng = np.random.default_rng(seed)
        self.see_range = see_range_m
        self.half_fov = math.radians(NAV.hfov_deg / 2 - fov_margin_deg)
        self.scan_rad = math.radians(scan_deg) - 1e-3
        self.tolerance = waypoint_tolerance_m
        self.targets = self.finder.targets
        self.waypoints = self._room_waypoints()
        self._fields: dict[int, np.ndarray] = {}  # room -> geodesic field to its waypoint (replans reuse it)
        self.reset()

    def reset(self) -> None:
        self.finder.reset()
        self.seen = False
        self.looked: set[int] = set()  # rooms looked around in
        self._scan: tuple[int, float] | None = None  # (room id, radians turned so far)
        self._last_yaw: float | None = None
        self._goal_room: int | None = None
        self._plan: list[int] = []
        self._expected: tuple[float, float, float] | None = None

    # ------------------------------------------------------------------ perception (privileged, geometric)
    def sees_goal(self, x: float, y: float, yaw: float) -> bool:
        """Whether a goal instance is in view: close enough, inside the field of view, no wall between."""
        grid = self.house.geo.grid
        for tx, ty in self.targets:
            d = math.hypot(tx - x, ty - y)
            if d > self.see_range or abs(_wrap(math.atan2(ty - y, tx - x) - yaw)) > self.half_fov:
                continue
            n = max(2, int(d / (grid.cell / 2)))
            blocked = False
            for k in range(n):
                i, j = grid.to_cell(x + (tx - x) * k / n, y + (ty - y) * k / n)
                if grid.inside(i, j) and grid.walls[i, j]:
                    blocked = True
                    break
            if not blocked:
                return True
        return False

    def _room_waypoints(self) -> dict[int, tuple[float, float]]:
        """Per room, the navigable cell nearest its centre (rooms without navigable floor are skipped)."""
        grid = self.house.geo.grid
        ii, jj = np.nonzero(grid.navigable)
        xs = grid.x0 + (jj + 0.5) * grid.cell
        ys = grid.y0 + (ii + 0.5) * grid.cell
        out = {}
        for room in self.house.spec.rooms:
            inside = (xs >= room.x0) & (xs <= room.x1) & (ys >= room.y0) & (ys <= room.y1)
            if inside.any():
                cx, cy = room.center
                d = np.hypot(xs[inside] - cx, ys[inside] - cy)
                k = int(np.argmin(d))
                out[room.room_id] = (float(xs[inside][k]), float(ys[inside][k]))
        return out

    # ------------------------------------------------------------------ acting
    def _room_id(self, x: float, y: float) -> int:
        room = self.house.spec.room_at(x, y)
        return -1 if room is None else room.room_id

    def _next_room(self, x: float, y: float) -> int | None:
        left = [r for r in self.waypoints if r not in self.looked]
        if not left:
            return None
        field = self.house.geo.point_distance_field(x, y)
        grid = self.house.geo.grid

        def dist(r: int) -> float:
            return float(field[grid.to_cell(*self.waypoints[r])])

        best = min(left, key=dist)
        return best if math.isfinite(dist(best)) else None

    def _plan_to(self, room: int, x: float, y: float, yaw: float) -> list[int] | None:
        wx, wy = self.waypoints[room]
        if room not in self._fields:
            self._fields[room] = self.house.geo.point_distance_field(wx, wy)
        field = self._fields[room]
        found = self.finder.search_poses(x, y, yaw, field,
                                         lambda px, py: math.hypot(px - wx, py - wy) <= self.tolerance)
        return None if found is None else found[0]

    def _search_action(self, x: float, y: float, yaw: float) -> int | None:
        """The next searching action, or None when the search is over (hand over to the finder)."""
        turned = 0.0 if self._last_yaw is None else _wrap(yaw - self._last_yaw)
        self._last_yaw = yaw
        if self._scan is None and not self.looked:  # look around where it starts
            self._scan = (self._room_id(x, y), 0.0)
        elif self._scan is not None:
            self._scan = (self._scan[0], self._scan[1] + turned)
        if self._scan is not None:
            if self._scan[1] < self.scan_rad:
                self._expected = None
                return TURN_LEFT
            self.looked.add(self._scan[0])
            self._scan, self._goal_room = None, None
        while True:
            if self._goal_room is None:
                self._goal_room = self._next_room(x, y)
                self._expected = None
                if self._goal_room is None:
                    return None
            wx, wy = self.waypoints[self._goal_room]
            if math.hypot(x - wx, y - wy) <= self.tolerance:  # arrived: look around here
                self._scan = (self._goal_room, 0.0)
                self._expected = None
                return TURN_LEFT
            here = (x, y, yaw)
            on_plan = bool(self._plan) and _same_pose(here, self._expected)
            if not on_plan:
                plan = self._plan_to(self._goal_room, x, y, yaw)
                if not plan:  # unreachable waypoint: skip that room
                    self.looked.add(self._goal_room)
                    self._goal_room = None
                    continue
                self._plan = plan
            action = self._plan.pop(0)
            self._expected = self.finder.next_pose(x, y, yaw, action)
            return action

    def optimal_action(self, pose: tuple[float, float, float, float]) -> int:
        x, y, yaw, tilt = pose
        if abs(tilt) > 1e-3:  # level the camera first
            return LOOK_DOWN if tilt > 0 else LOOK_UP
        if not self.seen and self.sees_goal(x, y, yaw):
            self.seen = True
        if not self.seen:
            action = self._search_action(x, y, yaw)
            if action is not None:
                return action
            self.seen = True  # searched everywhere: walk to the nearest instance anyway
        return self.finder.optimal_action(pose)


def make_expert(kind: str, house: House, category: str, **kwargs) -> ShortestPathExpert | SearchExpert:
    """The expert `kind` (one of `EXPERTS`) for one episode."""
    if kind == "shortest":
        return ShortestPathExpert(house, category, **kwargs)
    if kind == "search":
        return SearchExpert(house, category, **kwargs)
    raise ValueError(f"unknown expert {kind!r} (expected one of: {', '.join(EXPERTS)})")

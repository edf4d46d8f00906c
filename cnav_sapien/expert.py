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
"""

from __future__ import annotations

import heapq
import math

import numpy as np

from .constants import LOOK_DOWN, LOOK_UP, MOVE_FORWARD, NAV, STOP, TURN_LEFT, TURN_RIGHT
from .geometry import wrap_angle as _wrap
from .scenes.cache import House

EXPERT_VERSION = 2  # bump when the expert's actions change (2: stops 0.5 m inside the success region)


class ShortestPathExpert:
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
    def _step(self, x: float, y: float, yaw: float, a: int) -> tuple[float, float, float]:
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
        geo = self.house.geo
        field = geo.stop_distance_field(self.category, self.stop_distance)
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
            if self._in_stop_region(pose[0], pose[1]):
                goal_key = k
                break
            expansions += 1
            for a in (MOVE_FORWARD, TURN_LEFT, TURN_RIGHT):
                nxt = self._step(*pose, a)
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
            return []
        actions, k = [], goal_key
        while parents[k] is not None:
            k, a = parents[k]
            actions.append(a)
        actions.reverse()
        gx, gy, gyaw = poses[goal_key]
        return actions + self._facing_actions(gx, gy, gyaw)

    def _in_stop_region(self, x: float, y: float) -> bool:
        return self.house.geo.in_stop_region(self.category, self.stop_distance, x, y)

    # ------------------------------------------------------------------ acting
    def optimal_action(self, pose: tuple[float, float, float, float]) -> int:
        x, y, yaw, tilt = pose
        if abs(tilt) > 1e-3:  # level the camera first
            return LOOK_DOWN if tilt > 0 else LOOK_UP
        here = (x, y, yaw)
        on_plan = self._expected is not None and all(
            abs(a - b) < 1e-6 for a, b in zip(here, self._expected, strict=True))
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
        self._expected = self._step(x, y, yaw, action)
        return action

    def act(self, pose: tuple[float, float, float, float]) -> int:
        """The optimal action, or with probability `noise` a random movement action (never `stop`)."""
        action = self.optimal_action(pose)
        if self.noise > 0 and action != STOP and self.rng.random() < self.noise:
            self._expected = None
            return int(self.rng.choice([MOVE_FORWARD, TURN_LEFT, TURN_RIGHT]))
        return action

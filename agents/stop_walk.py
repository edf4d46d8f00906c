"""Walking the last metres on the agent's own map: where a goal-cue policy takes `stop` with the goal seen
but out of reach, it walks there around what is in the way, then stops (evaluation's `stop_walk`).

Why: the false stops of the stage-1 policies in houses of unseen furniture models end close to the goal more
often than a wrong detection would (docs/experiments/2026-12-18-efficientnet-stage1.md, section 21: of the
137 false stops of the chosen setting's eight eval draws, 49 within 1 m of the goal region), and section 15
found why walking straight on did not help: the policy stops *facing an obstacle* with the goal seen past it,
so the forward steps of `stop_approach` moved the agent nowhere. A way around needs a map and a planner, which
the zero-shot frontier agent already has (`agents.frontier`): its open3d map of the agent's own depth and
pose, the goal detector's sighting placed on it, Dijkstra on the traversable cells. This module lends them to
the learned policy for the one decision it gets wrong there: where to stand when it stops.

Only what the agent senses is used (depth, `gps` / `compass`, tilt, the frozen goal detector's answer), never
the simulator's geometry, so it is a part of the agent, chosen on validation houses like the stop gate.

One episode (`StopWalker`, one per row of a rollout):
1. every frame is fused into the map (`observe`), and the executed action recorded (`end_step`);
2. when the policy's decoded action is `stop` (after the stop gate and threshold), the frame's goal cue is
   placed on the map (`FrontierExplorer.sighting_spot`); within `reach_m` of it the agent stops as the policy
   said; otherwise it walks, whatever the policy says, along the planned path to a reachable cell within
   `reach_m` of the spot, and stops there;
3. a walk stops early when no such cell is reachable on the map, or after `WALK_STEPS` actions.
A walk always ends in a stop, so it never turns a stop into a time-out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from cnav_sapien.constants import STOP

from .frontier import FrontierConfig, FrontierExplorer, GoalCue

WALK_EXPLORER = FrontierConfig(scan_turns=0)
"""the map and planner's constants: the frontier agent's, without its look around (the policy moves)"""
WALK_STEPS = 40
"""actions of one walk at most: about 5 m of moves with the turns between them, beyond the 1-3 m short of the
goal of the false stops it is for; a walk that cannot arrive (a misplaced sighting) costs these at most"""


class StopWalker:
    """One episode's map and the walk to the goal spot it may start at the policy's stop.

    Examples:
        >>> import numpy as np
        >>> walker = StopWalker(reach_m=0.8)
        >>> depth = np.full((128, 128, 1), 3.0, dtype=np.float32)     # a wall 3 m ahead
        >>> walker.observe(depth, gps=(0.0, 0.0), yaw=0.0, tilt=0.0, cue=GoalCue(0.9, 3.0, [0.0, 1.0, 0.0]))
        >>> walker.on_stop() != STOP                                  # the goal 3 m ahead: walk first
        True
    """

    def __init__(self, reach_m: float, config: FrontierConfig = WALK_EXPLORER):
        if not (math.isfinite(reach_m) and reach_m > 0):
            raise ValueError(f"reach_m must be a number of metres > 0, got {reach_m}")
        self.reach_m = float(reach_m)
        self.explorer = FrontierExplorer(config)
        self.spot: tuple[float, float] | None = None  # the goal spot of the walk under way
        self.steps = 0  # actions walked
        self.done = False  # the walk ended (in a stop)
        self._pose: tuple[float, float, float] | None = None  # x, y, yaw of the last observed frame

    @property
    def walking(self) -> bool:
        return self.spot is not None and not self.done

    def observe(self, depth: np.ndarray, gps: Sequence[float], yaw: float, tilt: float, cue: GoalCue | None
                ) -> None:
        """Fuse this frame (and its goal cue) into the map."""
        self.explorer.observe(depth, gps, yaw, tilt, cue)
        self._pose = (float(gps[0]), float(gps[1]), float(yaw))

    def end_step(self, action: int) -> None:
        """The action the env executes after this frame."""
        self.explorer.end_step(action)

    def on_stop(self) -> int:
        """The policy takes stop at the last observed frame: STOP where the goal spot is within reach (or none
        is placed), else the first action of the walk."""
        assert self._pose is not None, "on_stop needs an observed frame (observe first)"
        x, y, _ = self._pose
        spot = self.explorer.sighting_spot()
        if spot is None or math.hypot(spot[0] - x, spot[1] - y) <= self.reach_m:
            return STOP
        self.spot = spot
        return self.next_action()

    def next_action(self) -> int:
        """The walk's action at the last observed frame; STOP (and the walk over) at the spot, when it is out
        of reach on the map, or after WALK_STEPS actions."""
        assert self.spot is not None and self._pose is not None, "next_action needs a walk under way (on_stop)"
        x, y, yaw = self._pose
        action = None
        if self.steps < WALK_STEPS and math.hypot(self.spot[0] - x, self.spot[1] - y) > self.reach_m:
            action = self.explorer.walk_action(self.spot, self.reach_m, x, y, yaw)
        if action is None:
            self.done = True
            return STOP
        self.steps += 1
        return action

"""The walk on the agent's own map at a learned policy's stop (`agents.stop_walk`): it walks to a goal spot out
of reach, around an obstacle the forward approach would walk into, stops within reach, and gives up (stops)
when the spot cannot be reached or the steps are spent."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.frontier import GoalCue
from agents.stop_walk import WALK_STEPS, StopWalker
from cnav_sapien.constants import MOVE_FORWARD, NAV, STOP, TURN_LEFT, TURN_RIGHT

WALL = np.full((128, 128, 1), 3.0, dtype=np.float32)  # a wall 3 m ahead, filling the view
CENTRE = [0.0, 1.0, 0.0]  # the detector's bands: the goal in the middle of the image


def walker_facing_wall(distance_m: float = 3.0, visible: float = 0.9) -> StopWalker:
    walker = StopWalker(reach_m=0.8)
    walker.observe(WALL, gps=(0.0, 0.0), yaw=0.0, tilt=0.0, cue=GoalCue(visible, distance_m, CENTRE))
    return walker


def test_a_spot_within_reach_stops_at_once():
    walker = StopWalker(reach_m=0.8)
    near_wall = np.full((128, 128, 1), 0.6, dtype=np.float32)
    walker.observe(near_wall, gps=(0.0, 0.0), yaw=0.0, tilt=0.0, cue=GoalCue(0.9, 0.6, CENTRE))
    assert walker.on_stop() == STOP
    assert not walker.walking and walker.steps == 0


def test_no_cue_stops_as_the_policy_said():
    walker = StopWalker(reach_m=0.8)
    walker.observe(WALL, gps=(0.0, 0.0), yaw=0.0, tilt=0.0, cue=None)
    assert walker.on_stop() == STOP and walker.steps == 0


def test_walks_straight_to_a_spot_ahead_and_stops_within_reach():
    """The goal sighted on the wall 3 m ahead: forward moves until within 0.8 m of the spot, then stop."""
    walker = walker_facing_wall()
    x, actions = 0.0, []
    action = walker.on_stop()
    while action != STOP and len(actions) < WALK_STEPS + 1:
        actions.append(action)
        walker.end_step(action)
        if action == MOVE_FORWARD:
            x += NAV.forward_step_m
        depth = np.full((128, 128, 1), 3.0 - x, dtype=np.float32)
        walker.observe(depth, gps=(x, 0.0), yaw=0.0, tilt=0.0, cue=GoalCue(0.9, 3.0 - x, CENTRE))
        action = walker.next_action()
    assert set(actions) == {MOVE_FORWARD}
    assert 3.0 - x <= walker.reach_m + 0.05 and 3.0 - x > walker.reach_m - NAV.forward_step_m
    assert walker.steps == len(actions) and walker.done and not walker.walking


def test_turns_around_an_obstacle_between_the_agent_and_the_spot():
    """An obstacle right ahead (what a refused move or the depth marks) with free floor beside it: the first
    action of the walk is a turn, not the forward move `stop_approach` would make into it."""
    walker = walker_facing_wall()
    m = walker.explorer.map
    for x in np.arange(0.0, 2.6, 0.1):  # floor seen on both sides (as a look around would have)
        for y in np.arange(-1.5, 1.51, 0.1):
            m.mark_free(float(x), float(y), 0.1)
    for y in np.arange(-0.4, 0.41, 0.1):
        m.mark_obstacle(0.7, float(y), 0.1)
    action = walker.on_stop()
    assert action in (TURN_LEFT, TURN_RIGHT)
    assert walker.walking and walker.steps == 1
    clear = walker_facing_wall()  # the same without the obstacle: straight on
    assert clear.on_stop() == MOVE_FORWARD


def test_an_unreachable_spot_and_spent_steps_end_in_a_stop():
    walker = walker_facing_wall()
    m = walker.explorer.map
    for angle in np.linspace(0, 2 * math.pi, 64, endpoint=False):  # walled in: nothing is reachable
        m.mark_obstacle(0.45 * math.cos(angle), 0.45 * math.sin(angle), 0.1)
    assert walker.on_stop() == STOP and walker.done and walker.steps == 0

    stuck = walker_facing_wall()
    action = stuck.on_stop()
    for _ in range(WALK_STEPS + 3):  # the agent never moves (every move refused, say)
        if action == STOP:
            break
        stuck.end_step(action)
        stuck.observe(WALL, gps=(0.0, 0.0), yaw=0.0, tilt=0.0, cue=GoalCue(0.9, 3.0, CENTRE))
        action = stuck.next_action()
    assert action == STOP and stuck.steps == WALK_STEPS


def test_reach_must_be_positive():
    with pytest.raises(ValueError, match="reach_m must be a number of metres > 0"):
        StopWalker(reach_m=0.0)

"""The dense reward of CNavObjectNav-v1 is progress in geodesic distance since the previous step of the *same*
episode (minus 0.01 a step, plus 2.5 on success): each episode's first step is measured against that
episode's own start distance, not against where the previous episode ended."""

from __future__ import annotations

import math

import gymnasium as gym
import pytest

import cnav_sapien  # noqa: F401  (registers the env)
from cnav_sapien.constants import MOVE_FORWARD, NAV, TURN_LEFT
from cnav_sapien.episodes import Episode, save_episodes
from cnav_sapien.geodesic import GeodesicMap, build_occupancy
from cnav_sapien.scenes.handmade import corridor_spec

SEED = 42  # a train-range seed for the hand-made corridor
STEP_COST = 0.01


@pytest.fixture(scope="module")
def corridor(tmp_path_factory):
    """A 6 m corridor with a toilet at its far end; episode 0 starts at x=0.6, episode 1 at x=2.6, both facing
    the toilet, so their start distances differ by 2 m."""
    d = tmp_path_factory.mktemp("corridor")
    spec = corridor_spec(length=6.0, width=1.2, seed=SEED)
    spec.save(d / f"house_{SEED}.json")
    geo = GeodesicMap(build_occupancy(spec))
    starts = (0.6, 2.6)
    episodes = [Episode(f"corridor-{i}", SEED, x, 0.6, 0.0, "toilet", round(geo.distance("toilet", x, 0.6), 4),
                        "hm3d", 2, "train") for i, x in enumerate(starts)]
    save_episodes(d / "episodes.json", episodes)
    env = gym.make("CNavObjectNav-v1", preset="tiny", house_range="train", episodes_path=str(d / "episodes.json"),
                   scene_dir=str(d), image_size=32, reward_mode="dense")
    yield env
    env.close()


def _reward(env, action) -> float:
    _, reward, *_ = env.step(action)
    return float(reward.reshape(-1)[0])


def test_first_step_of_each_episode_is_rewarded_against_its_own_start(corridor):
    env = corridor
    env.reset(options={"episode_index": 0})
    start_0 = env.unwrapped.distance_to_goal()
    assert math.isclose(_reward(env, MOVE_FORWARD), NAV.forward_step_m - STEP_COST, abs_tol=1e-6)
    for _ in range(3):
        _reward(env, MOVE_FORWARD)
    assert env.unwrapped.distance_to_goal() < start_0 - 0.9  # the first episode ends a metre closer

    env.reset(options={"episode_index": 1})
    start_1 = env.unwrapped.distance_to_goal()
    assert abs(start_1 - (start_0 - 2.0)) < 0.1
    assert math.isclose(_reward(env, TURN_LEFT), -STEP_COST, abs_tol=1e-6)  # a turn in place: no progress

    env.reset(options={"episode_index": 1})
    before = env.unwrapped.distance_to_goal()
    reward = _reward(env, MOVE_FORWARD)
    assert math.isclose(reward, before - env.unwrapped.distance_to_goal() - STEP_COST, abs_tol=1e-6)
    assert math.isclose(reward, NAV.forward_step_m - STEP_COST, abs_tol=1e-6)


def test_reward_after_set_state_dict_is_measured_from_the_restored_pose(corridor):
    env = corridor
    env.reset(options={"episode_index": 0})
    state = env.unwrapped.get_state_dict()
    for _ in range(4):
        _reward(env, MOVE_FORWARD)
    env.unwrapped.set_state_dict(state)
    assert math.isclose(_reward(env, TURN_LEFT), -STEP_COST, abs_tol=1e-6)

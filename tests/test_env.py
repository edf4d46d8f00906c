"""CNavObjectNav-v1: exact motion, refused collisions, success only on stop in the goal region, SPL,
gymnasium's check_env through CPUGymWrapper, RecordEpisode, state round trip, bad input."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import cnav_sapien  # noqa: F401  (registers the env)
from cnav_sapien.constants import LOOK_DOWN, LOOK_UP, MOVE_FORWARD, NAV, STOP, TURN_LEFT, TURN_RIGHT
from cnav_sapien.envs import EnvConfigError
from cnav_sapien.episodes import Episode, save_episodes
from cnav_sapien.scenes.handmade import corridor_spec

SEED = 42  # a train-range seed for the hand-made corridor


@pytest.fixture(scope="module")
def corridor_env(tmp_path_factory):
    """The env on a hand-made 6 m corridor with a toilet at its far end, start at x=0.6 facing +x."""
    d = tmp_path_factory.mktemp("corridor")
    spec = corridor_spec(length=6.0, width=1.2, seed=SEED)
    spec.save(d / f"house_{SEED}.json")
    from cnav_sapien.geodesic import GeodesicMap, build_occupancy

    d0 = GeodesicMap(build_occupancy(spec)).distance("toilet", 0.6, 0.6)
    episodes = [Episode("corridor-0", SEED, 0.6, 0.6, 0.0, "toilet", round(d0, 4), "hm3d", 2, "train"),
                Episode("corridor-1", SEED, 0.6, 0.6, math.pi, "toilet", round(d0, 4), "hm3d", 2, "train")]
    save_episodes(d / "episodes.json", episodes)
    env = gym.make("CNavObjectNav-v1", preset="tiny", house_range="train", episodes_path=str(d / "episodes.json"),
                   scene_dir=str(d), image_size=64)
    yield env, d0
    env.close()


def test_observation_keys_and_types(corridor_env):
    env, _ = corridor_env
    obs, info = env.reset(seed=0)
    assert obs["rgb"].shape == (1, 64, 64, 3) and obs["rgb"].dtype == torch.uint8
    assert obs["depth"].shape == (1, 64, 64, 1) and obs["depth"].dtype == torch.float32
    # facing down a 6 m corridor: the far wall is several metres away in the image centre
    assert 3.0 < float(obs["depth"][0, 32, 32, 0]) < 6.0
    assert obs["gps"].shape == (1, 2) and torch.allclose(obs["gps"], torch.zeros(1, 2))
    assert int(obs["objectgoal"][0, 0]) == cnav_sapien.constants.CATEGORY_IDS["toilet"]
    assert int(obs["prev_action"][0, 0]) == 6
    assert env.unwrapped.goal_name == "toilet"
    assert not bool(info["success"])


def test_forward_and_turns_are_exact(corridor_env):
    env, _ = corridor_env
    env.reset(seed=0)
    x0, y0, yaw0, _ = env.unwrapped.agent_pose
    obs, *_ = env.step(MOVE_FORWARD)
    x1, y1, _, _ = env.unwrapped.agent_pose
    assert math.isclose(math.hypot(x1 - x0, y1 - y0), NAV.forward_step_m, abs_tol=1e-9)
    assert torch.allclose(obs["gps"], torch.tensor([[0.25, 0.0]]), atol=1e-6)
    env.step(TURN_LEFT)
    assert math.isclose(env.unwrapped.agent_pose[2] - yaw0, math.radians(30), abs_tol=1e-9)
    obs, *_ = env.step(TURN_RIGHT)
    env.step(TURN_RIGHT)
    assert math.isclose(env.unwrapped.agent_pose[2] - yaw0, -math.radians(30), abs_tol=1e-9)
    assert int(obs["prev_action"][0, 0]) == TURN_RIGHT


def test_tilt_clamps(corridor_env):
    env, _ = corridor_env
    env.reset(seed=0)
    for _ in range(3):
        env.step(LOOK_UP)
    assert math.isclose(env.unwrapped.agent_pose[3], math.radians(NAV.tilt_limit_deg))
    for _ in range(4):
        env.step(LOOK_DOWN)
    assert math.isclose(env.unwrapped.agent_pose[3], -math.radians(NAV.tilt_limit_deg))


def test_move_into_wall_is_refused(corridor_env):
    env, _ = corridor_env
    env.reset(seed=1)  # facing -x, the corridor's closed end 0.6 m behind the start
    poses = []
    for _ in range(4):
        env.step(MOVE_FORWARD)
        poses.append(env.unwrapped.agent_pose[:2])
    assert poses[-1] == poses[-2]  # blocked: the agent stays
    assert env.unwrapped.agent_pose[0] > NAV.robot_radius_m
    _, _, _, _, info = env.step(TURN_LEFT)
    assert float(info["path_length"]) == pytest.approx(0.25 * sum(
        1 for a, b in zip([(0.6, 0.6)] + poses[:-1], poses, strict=True) if a != b))


def test_stop_outside_goal_fails_and_inside_succeeds_with_spl(corridor_env):
    env, d0 = corridor_env
    env.reset(seed=0)
    _, _, term, _, info = env.step(STOP)
    assert bool(term) and not bool(info["success"]) and float(info["spl"]) == 0.0
    env.reset(seed=0)
    steps = 0
    while not env.unwrapped.house.geo.in_goal_region("toilet", *env.unwrapped.agent_pose[:2]):
        _, _, term, _, info = env.step(MOVE_FORWARD)
        steps += 1
        assert not bool(term)
    assert float(info["distance_to_goal"]) == 0.0
    _, _, term, _, info = env.step(STOP)
    path = 0.25 * steps
    assert bool(term) and bool(info["success"])
    assert float(info["spl"]) == pytest.approx(d0 / max(d0, path), rel=1e-5)
    assert float(info["soft_spl"]) == pytest.approx(d0 / max(d0, path), rel=1e-5)


def test_state_dict_round_trip(corridor_env):
    env, _ = corridor_env
    base = env.unwrapped
    env.reset(seed=0)
    env.step(MOVE_FORWARD)
    env.step(TURN_LEFT)
    state = base.get_state_dict()
    pose = base.agent_pose
    env.step(MOVE_FORWARD)
    base.set_state_dict(state)
    assert base.agent_pose == pose
    assert int(state["cnav"]["goal"][0]) == cnav_sapien.constants.CATEGORY_IDS["toilet"]


def test_bad_actions_and_config(corridor_env):
    env, _ = corridor_env
    env.reset(seed=0)
    with pytest.raises(ValueError, match="outside 0 .. 5"):
        env.step(9)
    with pytest.raises(ValueError, match="unknown split 'hm4d'"):
        gym.make("CNavObjectNav-v1", split="hm4d")
    with pytest.raises(EnvConfigError, match="unknown category 'sofaa'"):
        gym.make("CNavObjectNav-v1", categories=["sofaa"])
    with pytest.raises(EnvConfigError, match="unknown house_range"):
        gym.make("CNavObjectNav-v1", house_range="test")
    with pytest.raises(EnvConfigError, match="unknown expert 'oracle'"):
        gym.make("CNavObjectNav-v1", expert_observation=True, expert="oracle")


def test_generated_house_expert_succeeds():
    env = gym.make("CNavObjectNav-v1", preset="tiny", house_range="eval", stages=[1], image_size=32,
                   expert_observation=True)
    obs, _ = env.reset(seed=0)
    for _ in range(NAV.max_episode_steps):
        obs, _, term, trunc, info = env.step(int(obs["expert_action"][0, 0]))
        if bool(term) or bool(trunc):
            break
    assert bool(info["success"]) and float(info["spl"]) > 0.5
    env.close()


def test_check_env_on_cpu_wrapper():
    from gymnasium.utils.env_checker import check_env
    from mani_skill.utils.wrappers import CPUGymWrapper

    env = CPUGymWrapper(gym.make("CNavObjectNav-v1", preset="tiny", house_range="eval", stages=[2], image_size=32))
    # the close check re-makes the env from its spec, which ManiSkill's TimeLimitWrapper does not support
    check_env(env, skip_render_check=True, skip_close_check=True)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    env.close()


def test_record_episode_writes_video(tmp_path):
    from mani_skill.utils.wrappers import RecordEpisode

    env = gym.make("CNavObjectNav-v1", preset="tiny", house_range="eval", stages=[1], image_size=32,
                   render_mode="rgb_array")
    env = RecordEpisode(env, output_dir=str(tmp_path), save_trajectory=True, save_video=True, video_fps=10,
                        max_steps_per_video=20)
    env.reset(seed=0)
    for a in (MOVE_FORWARD, TURN_LEFT, MOVE_FORWARD, TURN_RIGHT, MOVE_FORWARD, STOP):
        env.step(a)
    env.close()
    assert list(tmp_path.glob("*.mp4"))
    assert list(tmp_path.glob("*.h5"))
    np.testing.assert_equal(len(list(tmp_path.glob("*.json"))) >= 1, True)


def test_visible_object_columns_locate_the_goal(corridor_env):
    """The toilet at the corridor's far end is in view, in the middle bands, when facing it, and not behind."""
    env, _ = corridor_env
    env.reset(options={"episode_index": 0})
    base = env.unwrapped
    toilets = [o.object_id for o in base.house.spec.objects if o.category == "toilet"]
    seen = base.visible_object_columns(min_pixels=5, columns=4)
    assert toilets and toilets[0] in seen
    pixels, depth, bands = seen[toilets[0]]
    assert bands.shape == (4,) and int(bands.sum()) == pixels
    assert bands[1] + bands[2] > bands[0] + bands[3]  # straight ahead: mostly in the centre half
    assert 3.0 < depth < 6.5
    assert {k: v for k, v in base.visible_objects(5).items()} == {k: (n, d) for k, (n, d, _) in seen.items()}
    env.reset(options={"episode_index": 1})  # facing away
    assert toilets[0] not in env.unwrapped.visible_object_columns(min_pixels=5, columns=4)


def test_frustum_culling_gives_the_same_pictures_and_restores_every_body():
    """Culling leaves out only furniture no pixel shows: the same RGB and depth, bit for bit, as the unculled
    env along a walk that turns and tilts, while it does cull something; every body renders again after."""
    kwargs = dict(preset="tiny", house_range="eval", stages=[1], image_size=64)
    culled_env = gym.make("CNavObjectNav-v1", **kwargs)
    plain_env = gym.make("CNavObjectNav-v1", frustum_culling=False, **kwargs)
    a, _ = culled_env.reset(seed=1)
    b, _ = plain_env.reset(seed=1)
    rng = np.random.default_rng(0)
    culled, frames = 0, 0
    for _ in range(40):
        for key in ("rgb", "depth"):
            assert torch.equal(a[key], b[key]), f"{key} differs after {frames} steps"
        culler = culled_env.unwrapped._culler
        culled += culler.culled_last
        assert all(body.is_enabled for body in culler.bodies), "a culled body was not put back"
        action = int(rng.choice([MOVE_FORWARD, TURN_LEFT, TURN_RIGHT, LOOK_UP, LOOK_DOWN]))
        a, *_ = culled_env.step(action)
        b, *_ = plain_env.step(action)
        frames += 1
    assert plain_env.unwrapped._culler.bodies == [] and culled > 0, "the walk never culled: the test tests nothing"
    culled_env.close()
    plain_env.close()


def test_frustum_culler_keeps_what_is_ahead_and_culls_what_is_behind():
    from cnav_sapien.envs.culling import FrustumCuller

    class Box:
        def __init__(self, lo, hi):
            self.lo, self.hi = lo, hi

        def get_global_aabb_fast(self):
            return self.lo, self.hi

    # OpenGL camera at the origin looking down -z, 90 deg fov, near 0.1, far 10
    n, f = 0.1, 10.0
    projection = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, -(f + n) / (f - n), -2 * f * n / (f - n)],
                           [0, 0, -1, 0]])
    boxes = [Box([-0.5, -0.5, -3.5], [0.5, 0.5, -2.5]),  # ahead
             Box([-0.5, -0.5, 2.5], [0.5, 0.5, 3.5]),  # behind
             Box([5.0, -0.5, -2.0], [6.0, 0.5, -1.0]),  # right of the 45 deg half-angle
             Box([-0.5, -0.5, -20.0], [0.5, 0.5, -15.0]),  # beyond far
             Box([0.5, -0.5, -2.0], [3.0, 0.5, -1.0])]  # straddles the right plane: kept
    assert FrustumCuller(boxes).outside(projection).tolist() == [False, True, True, True, False]


def test_bench_env_reports_env_raw_and_the_culling_gain():
    from cnav_sapien.bench import bench_env

    out = bench_env(image_size=32, steps=5, preset="tiny", repeats=1)
    assert {"env_steps_per_s", "raw_render_per_s", "ratio", "raw_render_unculled_per_s", "culling_speedup"} <= set(out)
    assert out["ratio"] == pytest.approx(out["env_steps_per_s"] / out["raw_render_per_s"], rel=0.05)
    assert out["culling_speedup"] == pytest.approx(out["raw_render_per_s"] / out["raw_render_unculled_per_s"], rel=0.05)

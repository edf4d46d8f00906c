"""`make_torchrl_env`: specs, keys, the expert's rollout and the episode schedule (procedural furniture, temp data)."""

from __future__ import annotations

import pytest
import torch
from torchrl.data import Categorical
from torchrl.envs.utils import check_env_specs

import cnav_sapien
from cnav_sapien.constants import NO_PREV_ACTION, NUM_ACTIONS, STOP
from cnav_sapien.episodes import get_episodes
from cnav_sapien.torchrl_env import INFO_KEYS, make_torchrl_env


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CNAV_DATA", str(tmp_path_factory.mktemp("cnav_data")))
        mp.setenv("LP_NUM_THREADS", "1")
        env = make_torchrl_env("hm3d", "tiny", stages=(1,), library="procedural")
        yield env
        env.close()


def test_package_exports_make_torchrl_env():
    assert cnav_sapien.make_torchrl_env is make_torchrl_env


def test_specs_and_flat_keys(env):
    check_env_specs(env)
    assert env.batch_size == torch.Size([])
    assert isinstance(env.action_spec, Categorical) and env.action_spec.space.n == NUM_ACTIONS
    assert env.action_spec.dtype == torch.int64 and env.action_spec.shape == torch.Size([])
    td = env.reset()
    expected = {"rgb": (torch.uint8, (128, 128, 3)), "depth": (torch.float32, (128, 128, 1)),
                "gps": (torch.float32, (2,)), "compass": (torch.float32, (1,)), "tilt": (torch.float32, (1,)),
                "objectgoal": (torch.int64, (1,)), "prev_action": (torch.int64, (1,)),
                "expert_action": (torch.int64, (1,)), "success": (torch.bool, (1,)), "spl": (torch.float32, (1,)),
                "episode_index": (torch.int64, (1,)), "scene_id": (torch.int64, (1,)), "step": (torch.int64, (1,))}
    for key, (dtype, shape) in expected.items():
        assert td[key].dtype == dtype and td[key].shape == torch.Size(shape), key
    assert set(INFO_KEYS) <= set(td.keys())
    assert int(td["prev_action"]) == NO_PREV_ACTION and int(td["step"]) == 0
    assert 0.0 <= float(td["depth"].min()) and float(td["depth"].max()) <= 10.0


def test_expert_rollout_reaches_the_goal(env):
    env.set_seed(0)
    rollout = env.rollout(500, lambda td: td.set("action", td["expert_action"][0]), break_when_any_done=True)
    assert rollout["next", "done"][-1].item() and not rollout["next", "done"][:-1].any()
    assert rollout["next", "success"][-1].item() and int(rollout["action"][-1]) == STOP
    assert torch.equal(rollout["step"][:, 0], torch.arange(rollout.shape[0]))
    assert 0.0 < float(rollout["next", "spl"][-1]) <= 1.0
    assert (rollout["episode_index"] == 0).all()
    assert torch.equal(rollout["next", "prev_action"][:, 0], rollout["action"])


def test_seed_sets_the_first_episode_of_plain_resets(env):
    n = len(get_episodes("hm3d", 1, "train", "tiny", library="procedural"))
    env.set_seed(n + 3)
    assert [int(env.reset()["episode_index"]) for _ in range(2)] == [3, 4]
    assert int(env.reset(options={"episode_index": 7})["episode_index"]) == 7
    assert int(env.reset()["episode_index"]) == 5

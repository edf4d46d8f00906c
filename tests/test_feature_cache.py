"""The feature cache: frames encoded once; the BC target is the expert's action where the demos record it."""

from __future__ import annotations

import torch
from tensordict import TensorDict

from agents.backbones import SmallBackboneConfig, small_backbones
from agents.feature_cache import FeatureCache, build_feature_cache
from cnav_sapien.constants import MOVE_FORWARD, NO_PREV_ACTION, STOP, TURN_LEFT, TURN_RIGHT

CONFIG = SmallBackboneConfig(image_size=32, rgb_channels=(8, 8, 8), rgb_dim=16, depth_channels=(8, 8, 8), depth_dim=8)


def _trajectory(traj_id: int, taken: list[int], expert: list[int]) -> TensorDict:
    n = len(taken)
    return TensorDict({
        "rgb": torch.randint(0, 256, (n, 32, 32, 3), dtype=torch.uint8), "depth": torch.rand(n, 32, 32, 1) * 4,
        "gps": torch.zeros(n, 2), "compass": torch.zeros(n, 1), "tilt": torch.zeros(n, 1),
        "prev_action": torch.tensor([NO_PREV_ACTION, *taken[:-1]]).view(n, 1),
        "objectgoal": torch.full((n, 1), 2), "action": torch.tensor(taken).view(n, 1),
        "expert_action": torch.tensor(expert).view(n, 1), "step": torch.arange(n).view(n, 1),
        "traj_id": torch.full((n, 1), traj_id),
    }, batch_size=[n])


def test_dart_demos_train_on_the_expert_action(tmp_path):
    torch.manual_seed(0)
    backbones = small_backbones(CONFIG).eval()
    taken = [MOVE_FORWARD, TURN_LEFT, MOVE_FORWARD, STOP]  # the TURN_LEFT was injected noise
    expert = [MOVE_FORWARD, MOVE_FORWARD, TURN_RIGHT, STOP]  # what the expert wanted at each state
    clean = [MOVE_FORWARD, MOVE_FORWARD, STOP]
    build_feature_cache([_trajectory(7, taken, expert), _trajectory(8, clean, clean)], backbones, tmp_path / "c",
                        with_bev=False)
    cache = FeatureCache(tmp_path / "c")
    assert len(cache) == 2 and cache.meta["frames"] == 7
    noisy = cache.trajectory(0)
    assert noisy["action"].tolist() == expert  # the BC target
    assert noisy["prev_action"].tolist() == [NO_PREV_ACTION, *taken[:-1]]  # the input: what was done
    assert cache.trajectory(1)["action"].tolist() == clean and int(noisy["traj_id"][0]) == 7
    assert noisy["rgb_feat"].shape == (4, 16) and noisy["depth_feat"].shape == (4, 8)


def test_rebuilding_an_identical_cache_leaves_the_one_in_use_in_place(tmp_path):
    """Two runs that encode the same stage at once: the second keeps the first's files (which the first has
    memory-mapped) instead of deleting them; a cache of other content is replaced."""
    torch.manual_seed(0)
    backbones = small_backbones(CONFIG).eval()
    trajs = [_trajectory(1, [MOVE_FORWARD, STOP], [MOVE_FORWARD, STOP])]
    build_feature_cache(trajs, backbones, tmp_path / "c", with_bev=False, source={"demos": "a"})
    first = FeatureCache(tmp_path / "c")
    inode = (tmp_path / "c" / "index.json").stat().st_ino
    build_feature_cache(trajs, backbones, tmp_path / "c", with_bev=False, source={"demos": "a"})
    assert (tmp_path / "c" / "index.json").stat().st_ino == inode
    assert first.trajectory(0)["action"].tolist() == [MOVE_FORWARD, STOP]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c"]  # no temporary folder left behind
    build_feature_cache(trajs, backbones, tmp_path / "c", with_bev=False, source={"demos": "b"})
    assert FeatureCache(tmp_path / "c").meta["source"] == {"demos": "b"}

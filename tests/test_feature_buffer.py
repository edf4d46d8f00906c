"""FeatureBuffer: keyframe writer, class-balanced sampler, sequences, dumps/loads, standalone use."""

from __future__ import annotations

import doctest
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from continual import feature_buffer
from continual.feature_buffer import ENTRY_KEYS, ClassBalancedSampler, FeatureBuffer, KeyframeWriter
from continual.keyframes import LOFSelector, UniformSelector
from continual.lof import select_keyframes

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "README.md"  # its "Feature buffer" section holds the usage example
NO_PREV = 6


def make_traj(traj_id: int, length: int, category: int, *, stage: int = 0, dim: int = 16, seed: int | None = None):
    gen = torch.Generator().manual_seed(traj_id if seed is None else seed)
    return FeatureBuffer.trajectory(
        features=torch.randn(length, dim, generator=gen),
        selection_features=torch.randn(length, 8, generator=gen),
        action=torch.randint(6, (length,), generator=gen),
        no_prev_action=NO_PREV,
        category=category,
        stage=stage,
        traj_id=traj_id,
    )


def filled(tmp_path: Path, name: str = "scratch", **kwargs) -> tuple[FeatureBuffer, list[TensorDict]]:
    buffer = FeatureBuffer(
        max_size=2000, scratch_dir=tmp_path / name, generator=torch.Generator().manual_seed(0), **kwargs
    )
    trajs = [make_traj(i, 30 + 7 * i, category=i % 3, stage=i // 6) for i in range(12)]
    for traj in trajs:
        buffer.extend(traj)
    return buffer, trajs


def stored(buffer: FeatureBuffer) -> TensorDict:
    return buffer.storage[:].to_tensordict()


def test_trajectory_helper_schema():
    traj = make_traj(3, 5, category=2)
    assert set(ENTRY_KEYS) | {"selection_features"} == set(traj.keys())
    assert traj["prev_action"][0] == NO_PREV and torch.equal(traj["prev_action"][1:], traj["action"][:-1])
    assert traj["t"].tolist() == [0, 1, 2, 3, 4] and (traj["traj_id"] == 3).all()
    with pytest.raises(ValueError, match="no_prev_action"):
        FeatureBuffer.trajectory(features=torch.randn(3, 2), action=torch.zeros(3), category=0, stage=0, traj_id=0)


def test_writer_stores_lof_keyframes_only(tmp_path):
    buffer, trajs = filled(tmp_path)
    data = stored(buffer)
    assert "selection_features" not in data.keys()
    assert set(ENTRY_KEYS) <= set(data.keys())
    total = 0
    for traj in trajs:
        tid = int(traj["traj_id"][0])
        expected = select_keyframes(traj["selection_features"], max_ratio=0.5)  # the default cap
        rows = data[data["traj_id"] == tid]
        assert rows["t"].tolist() == expected.tolist()
        torch.testing.assert_close(rows["features"], traj["features"][expected])
        assert torch.equal(rows["prev_action"], traj["prev_action"][expected])
        total += expected.numel()
    assert len(buffer) == total == buffer.writer.frames_kept
    assert buffer.writer.frames_seen == sum(t.shape[0] for t in trajs)
    assert buffer.writer.trajectories_seen == 12 == buffer.num_trajectories()


def test_extend_returns_slot_or_minus_one(tmp_path):
    buffer = FeatureBuffer(max_size=100, scratch_dir=tmp_path / "s")
    traj = make_traj(0, 40, category=1)
    index = buffer.extend(traj)
    keep = select_keyframes(traj["selection_features"], max_ratio=0.5)
    assert index.shape == (40,)
    assert torch.equal(torch.nonzero(index >= 0).squeeze(1), keep)
    assert index[keep].tolist() == list(range(keep.numel()))


def test_several_trajectories_in_one_extend_match_one_by_one(tmp_path):
    trajs = [make_traj(i, 25, category=i) for i in range(3)]
    one_by_one = FeatureBuffer(max_size=500, scratch_dir=tmp_path / "a")
    for traj in trajs:
        one_by_one.extend(traj)
    batched = FeatureBuffer(max_size=500, scratch_dir=tmp_path / "b")
    rows = torch.cat(trajs)
    batched.extend(rows[torch.randperm(75, generator=torch.Generator().manual_seed(0))])

    def frames(td: TensorDict) -> list[tuple[int, int]]:
        return sorted(zip(td["traj_id"].tolist(), td["t"].tolist(), strict=True))

    assert frames(stored(batched)) == frames(stored(one_by_one))


@pytest.mark.parametrize(("selector", "per_traj"), [("full", 20), ("uniform", 10), (UniformSelector(ratio=0.25), 5)])
def test_selectors_without_features(tmp_path, selector, per_traj):
    buffer = FeatureBuffer(max_size=200, scratch_dir=tmp_path / "s", selector=selector)
    for i in range(3):
        buffer.extend(make_traj(i, 20, category=0).exclude("selection_features"))
    assert len(buffer) == 3 * per_traj


def test_feature_selectors_need_selection_features(tmp_path):
    buffer = FeatureBuffer(max_size=100, scratch_dir=tmp_path / "s", selector="cluster")
    with pytest.raises(KeyError, match="selection_features"):
        buffer.extend(make_traj(0, 20, category=0).exclude("selection_features"))
    buffer.extend(make_traj(0, 20, category=0))
    assert len(buffer) == 10


def test_budget_capped_lof_writer(tmp_path):
    buffer = FeatureBuffer(max_size=500, scratch_dir=tmp_path / "s", selector=LOFSelector(max_ratio=0.2))
    for i in range(4):
        buffer.extend(make_traj(i, 50, category=i))
    counts = torch.bincount(stored(buffer)["traj_id"])
    assert (counts <= 10).all() and (counts > 0).all()


def test_schema_validation(tmp_path):
    buffer = FeatureBuffer(max_size=100, scratch_dir=tmp_path / "s")
    with pytest.raises(KeyError, match="stage"):
        buffer.extend(make_traj(0, 10, category=0).exclude("stage"))
    bad = make_traj(0, 10, category=0)
    bad.set("action", bad["action"].float())
    with pytest.raises(TypeError, match="'action'"):
        buffer.extend(bad)
    cast = make_traj(0, 10, category=0)
    cast.set("action", cast["action"].int())
    buffer.extend(cast)
    assert stored(buffer)["action"].dtype == torch.long


def test_writer_works_in_plain_replay_buffer():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(50), writer=KeyframeWriter(selector="uniform"))
    index = rb.extend(TensorDict(obs=torch.randn(10, 3), batch_size=[10]))
    assert index.tolist() == [0, -1, 1, -1, -1, 2, -1, 3, -1, 4]
    assert len(rb) == 5 and rb.sample(4).shape == (4,)


def test_class_balanced_frames(tmp_path):
    buffer = FeatureBuffer(
        max_size=3000, scratch_dir=tmp_path / "s", selector="full", generator=torch.Generator().manual_seed(0)
    )
    for i, (category, length) in enumerate([(0, 20), (1, 200), (2, 200), (2, 200), (2, 200), (5, 60)]):
        buffer.extend(make_traj(i, length, category=category))
    assert buffer.categories().tolist() == [0, 1, 2, 5]
    n = 8000
    counts = torch.bincount(buffer.sample(n)["category"], minlength=6)[[0, 1, 2, 5]].double()
    # binomial(n, 1/4): sd = sqrt(n * 3/16) ~ 39; allow 5 sd
    assert ((counts - n / 4).abs() < 5 * (n * 3 / 16) ** 0.5).all(), counts
    frames = buffer.sample(n)
    in_cat0 = frames["t"][frames["category"] == 0]
    assert torch.bincount(in_cat0, minlength=20).min() > 0  # uniform over the category's frames


def test_class_balanced_within_trajectory(tmp_path):
    buffer = FeatureBuffer(
        max_size=1000,
        scratch_dir=tmp_path / "s",
        selector="full",
        within="trajectory",
        generator=torch.Generator().manual_seed(1),
    )
    for i, length in enumerate([10, 100, 300]):
        buffer.extend(make_traj(i, length, category=0))
    buffer.extend(make_traj(3, 50, category=1))
    n = 6000
    sample = buffer.sample(n)
    by_traj = torch.bincount(sample["traj_id"], minlength=4).double()
    expected = torch.tensor([n / 6, n / 6, n / 6, n / 2], dtype=torch.float64)
    assert ((by_traj - expected).abs() < 5 * (n * 0.25) ** 0.5).all(), by_traj


def test_sampler_rejects_unknown_within():
    with pytest.raises(ValueError, match="unknown within 'episode'"):
        ClassBalancedSampler(within="episode")


def test_sample_sequences_are_ordered_and_masked(tmp_path):
    buffer, _ = filled(tmp_path)
    data = stored(buffer)
    lengths = torch.bincount(data["traj_id"])
    for max_len in (None, 8):
        batch = buffer.sample_sequences(16, max_len=max_len)
        mask = batch["mask"]
        assert batch.batch_size[0] == 16 and mask.dtype == torch.bool
        assert batch.batch_size[1] == int(mask.sum(1).max())
        if max_len is not None:
            assert batch.batch_size[1] <= max_len
        n_real = mask.sum(1)
        assert torch.equal(mask, torch.arange(mask.shape[1]) < n_real.unsqueeze(1))  # a prefix
        for row in range(16):
            real = batch[row][mask[row]]
            tid = int(real["traj_id"][0])
            assert (real["traj_id"] == tid).all()
            assert (real["t"].diff() > 0).all()
            assert n_real[row] == min(int(lengths[tid]), max_len or 10**9)
            traj_t = data["t"][data["traj_id"] == tid].sort().values.tolist()
            first = traj_t.index(int(real["t"][0]))
            assert real["t"].tolist() == traj_t[first : first + int(n_real[row])]  # consecutive keyframes
            torch.testing.assert_close(real["features"], data["features"][real["index"]])
            pad = batch[row][~mask[row]]
            assert (pad["features"] == 0).all() and (pad["index"] == -1).all()


def test_sample_sequences_class_balanced(tmp_path):
    buffer = FeatureBuffer(
        max_size=2000, scratch_dir=tmp_path / "s", selector="uniform", generator=torch.Generator().manual_seed(2)
    )
    for i in range(10):
        buffer.extend(make_traj(i, 40, category=0 if i < 9 else 1))
    batch = buffer.sample_sequences(2000, max_len=4)
    share = (batch["category"][:, 0] == 1).double().mean()
    assert abs(share - 0.5) < 0.06


def test_partial_trajectories_after_wraparound(tmp_path):
    buffer = FeatureBuffer(max_size=50, scratch_dir=tmp_path / "s", selector="full")
    for i in range(3):
        buffer.extend(make_traj(i, 20, category=i))
    assert len(buffer) == 50
    assert torch.bincount(stored(buffer)["traj_id"]).tolist() == [10, 20, 20]
    batch = buffer.sample_sequences(30)
    assert (batch["t"][batch["mask"]] >= 0).all() and batch.batch_size[1] == 20


def test_nbytes(tmp_path):
    buffer, _ = filled(tmp_path)
    n = len(buffer)
    per_frame = 16 * 4 + 8 * (len(ENTRY_KEYS) - 1) + 8  # features float32, six longs, torchrl's index
    assert buffer.nbytes() == n * per_frame
    assert FeatureBuffer(max_size=10, scratch_dir=tmp_path / "empty").nbytes() == 0


def test_dumps_loads_round_trip(tmp_path):
    buffer, _ = filled(tmp_path, within="trajectory", selector=LOFSelector(k=10, max_ratio=0.4))
    buffer.sample(5)  # advance the generator before saving
    path = tmp_path / "ckpt"
    buffer.dumps(path)
    restored = FeatureBuffer(max_size=2000, scratch_dir=tmp_path / "restored")
    restored.loads(path)

    assert len(restored) == len(buffer) and restored.nbytes() == buffer.nbytes()
    assert (stored(restored) == stored(buffer)).all()
    assert restored.writer.state_dict() == buffer.writer.state_dict()
    assert restored.writer.selector.state_dict() == {"k": 10, "threshold": 1.0, "max_ratio": 0.4}
    assert restored.sampler.state_dict() == buffer.sampler.state_dict()
    assert restored.sampler.within == "trajectory"
    assert (restored.sample(64) == buffer.sample(64)).all()
    assert (restored.sample_sequences(8, max_len=5) == buffer.sample_sequences(8, max_len=5)).all()
    more = make_traj(99, 33, category=4, stage=2)
    assert torch.equal(restored.extend(more.clone()), buffer.extend(more.clone()))
    assert (stored(restored) == stored(buffer)).all()


def test_dumps_replaces_existing_checkpoint(tmp_path):
    buffer, _ = filled(tmp_path)
    path = tmp_path / "ckpt"
    buffer.dumps(path)
    buffer.extend(make_traj(50, 40, category=7))
    buffer.dumps(path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt", "scratch"]  # no staging left behind
    restored = FeatureBuffer(max_size=2000, scratch_dir=tmp_path / "r")
    restored.loads(path)
    assert len(restored) == len(buffer) and 7 in restored.categories().tolist()


def test_writer_and_sampler_state_dicts():
    writer = KeyframeWriter(selector=LOFSelector(k=5))
    writer.frames_seen, writer.frames_kept, writer.trajectories_seen = 10, 4, 1
    state = writer.state_dict()
    other = KeyframeWriter(selector="full")
    other.load_state_dict(state)
    assert other.state_dict() == state and isinstance(other.selector, LOFSelector)
    sampler = ClassBalancedSampler(within="trajectory", category_key="goal")
    fresh = ClassBalancedSampler()
    fresh.load_state_dict(sampler.state_dict())
    assert fresh.state_dict() == sampler.state_dict()


def test_empty_buffer(tmp_path):
    buffer = FeatureBuffer(max_size=10)
    assert len(buffer) == 0 and buffer.num_trajectories() == 0 and buffer.categories().numel() == 0
    with pytest.raises(RuntimeError, match="empty"):
        buffer.sample_sequences(2)
    with pytest.raises(RuntimeError, match="empty FeatureBuffer"):
        buffer.dumps(tmp_path / "ckpt")
    assert list(tmp_path.iterdir()) == []
    assert buffer.extend(make_traj(0, 0, category=0)).numel() == 0 and len(buffer) == 0


def test_trajectory_id_with_two_categories_is_rejected(tmp_path):
    buffer = FeatureBuffer(max_size=100, scratch_dir=tmp_path / "s", selector="full")
    buffer.extend(make_traj(0, 5, category=0))
    buffer.extend(make_traj(0, 5, category=1))
    with pytest.raises(ValueError, match="more than one category"):
        buffer.sample(4)


def test_docstring_examples():
    result = doctest.testmod(feature_buffer, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


def readme_snippet() -> str:
    section = DOC.read_text().split("## Feature buffer", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


CHECK_MODULES = """
import sys
import continual
print("PACKAGE", continual.__file__)
leaked = sorted(m for m in sys.modules if m.split(".")[0] in ("cnav_sapien", "agents"))
assert not leaked, leaked
print("STANDALONE-OK")
"""


def run_python(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["RL_LOGGING_LEVEL"] = "WARNING"
    return subprocess.run(
        [sys.executable, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300, check=False
    )


def test_readme_snippet_runs_in_repo_without_cnav_modules():
    proc = run_python(["-c", readme_snippet() + CHECK_MODULES], cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    assert "STANDALONE-OK" in proc.stdout


def test_readme_snippet_runs_in_plain_torchrl_project(tmp_path):
    package = tmp_path / "continual"
    package.mkdir()
    (package / "__init__.py").write_text("")
    for name in ("feature_buffer.py", "keyframes.py", "lof.py"):
        shutil.copy(REPO / "continual" / name, package / name)
    (tmp_path / "snippet.py").write_text(readme_snippet() + CHECK_MODULES)
    proc = run_python(["-E", "-s", "snippet.py"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert f"PACKAGE {package / '__init__.py'}" in proc.stdout
    assert "STANDALONE-OK" in proc.stdout

"""DAgger (`agents.dagger`): on-policy states labelled by the expert, in the format of the demonstrations.

The strongest check: a collection that always executes the expert's action (beta = 1) walks the expert's own
path, so its recorded labels and policy inputs equal the noise-free demonstration of the same episode and
its feature cache (the data DAgger adds is the data BC already trains on, only from other states).
"""

from __future__ import annotations

import json
import math

import pytest
import torch
from tiny_models import TINY_POLICY, tiny_backbone_config

from agents.backbones import small_backbones
from agents.dagger import (
    DaggerConfig,
    DaggerError,
    OnPolicyLabels,
    collect_on_policy,
    on_policy_pieces,
    on_policy_stats,
    rollout_train_episodes,
    spread_episodes,
)
from agents.registry import make_policy
from cnav_sapien import presets
from cnav_sapien.constants import MOVE_FORWARD, STOP, TURN_LEFT
from cnav_sapien.episodes import get_episodes, house_seeds

pytestmark = pytest.mark.usefixtures("one_thread")

TINY_BACKBONES = tiny_backbone_config(128)


@pytest.fixture(scope="module")
def backbones():
    torch.manual_seed(0)
    return small_backbones(TINY_BACKBONES).eval().requires_grad_(False)


@pytest.fixture(scope="module")
def tiny_demo_root(tmp_path_factory):
    """A data root holding noise-free tiny stage-1 demonstrations (procedural furniture)."""
    from cnav_sapien.demos import collect_demos

    root = tmp_path_factory.mktemp("dagger_data")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CNAV_DATA", str(root))
        collect_demos("hm3d", "tiny", (1,), workers=1, library="procedural", progress=False, noise=0.0)
    return root


class AlwaysStop(torch.nn.Module):
    """A policy that says `stop` at every step (the worst false stopper), with the interface of NavPolicy."""

    arch = "bev"  # so that the rollout builds (and records) the BEV map input too
    needs_features = True

    def initial_state(self, batch_size: int) -> None:
        return None

    def act(self, step_obs, state):
        logits = torch.full((step_obs.shape[0], 6), -10.0)
        logits[:, STOP] = 10.0
        return logits, None


def test_executed_action_mixture_and_false_stop_override():
    always_expert, never = OnPolicyLabels(beta=1.0), OnPolicyLabels(beta=0.0)
    assert always_expert.executed(7, 3, TURN_LEFT, MOVE_FORWARD) == MOVE_FORWARD
    assert never.executed(7, 3, TURN_LEFT, MOVE_FORWARD) == TURN_LEFT
    assert never.executed(7, 3, STOP, MOVE_FORWARD) == MOVE_FORWARD  # a false stop goes on with the expert
    assert never.executed(7, 3, STOP, STOP) == STOP  # agreeing stops end the episode
    assert OnPolicyLabels(continue_on_false_stop=False).executed(7, 3, STOP, MOVE_FORWARD) == STOP
    half = OnPolicyLabels(beta=0.5)
    draws = [half.executed(11, t, TURN_LEFT, MOVE_FORWARD) == MOVE_FORWARD for t in range(2000)]
    assert 0.45 < sum(draws) / len(draws) < 0.55
    assert draws == [half.executed(11, t, TURN_LEFT, MOVE_FORWARD) == MOVE_FORWARD for t in range(2000)]  # seeded
    with pytest.raises(DaggerError, match="beta"):
        OnPolicyLabels(beta=1.5)


def test_spread_episodes_keeps_every_category_and_spans_the_list():
    episodes = get_episodes("hm3d", 1, "train", "tiny", library="procedural")
    picked = spread_episodes(episodes, 2)
    by_category = {}
    for e in picked:
        by_category.setdefault(e.goal_category, []).append(episodes.index(e))
    assert set(by_category) == {e.goal_category for e in episodes}
    assert all(len(v) == 2 for v in by_category.values())
    assert picked == sorted(picked, key=episodes.index)  # file order (grouped by house) kept
    first_of = {c: min(i for i, e in enumerate(episodes) if e.goal_category == c) for c in by_category}
    assert all(v[0] == first_of[c] and v[1] > v[0] + 1 for c, v in by_category.items())  # spread, not the first two
    assert spread_episodes(episodes, None) == episodes
    with pytest.raises(DaggerError):
        spread_episodes(episodes, 0)


def test_rollout_preset_rolls_out_only_in_houses_the_demonstrations_never_visited(monkeypatch):
    """`--rollout-preset`: a larger preset's train houses minus the training preset's own (same house seeds,
    since a house's seed depends on its index only); a preset without further houses or with other houses
    is refused in one line."""
    from dataclasses import replace

    tiny = presets.get_preset("tiny")
    monkeypatch.setitem(presets.PRESETS, "tiny_x2", replace(tiny, name="tiny_x2", train_houses=5, demos_per_category=6))
    cfg = DaggerConfig(preset="tiny", rollout_preset="tiny_x2", library="procedural", episodes_per_category=2)
    picked = rollout_train_episodes(cfg)
    own, new = set(house_seeds(tiny, "train")), set(house_seeds(presets.get_preset("tiny_x2"), "train"))
    assert len(new - own) == 2 and own < new
    assert picked and {e.house_seed for e in picked} <= new - own
    assert {e.goal_category for e in picked} == {e.goal_category for e in get_episodes("hm3d", 1, "train", "tiny",
                                                                                       library="procedural")}
    default = rollout_train_episodes(DaggerConfig(preset="tiny", library="procedural", episodes_per_category=2))
    assert {e.house_seed for e in default} <= own
    from agents.dagger import _check

    with pytest.raises(DaggerError, match="no train houses beyond"):
        _check(DaggerConfig(preset="tiny_x2", rollout_preset="tiny"))
    with pytest.raises(DaggerError, match="other houses"):
        _check(DaggerConfig(preset="tiny", rollout_preset="small_x3"))


@pytest.mark.parametrize("policy_kind", ["expert_mixture", "always_stop"])
def test_expert_led_collection_reproduces_the_demonstration(backbones, tiny_demo_root, tmp_path, monkeypatch,
                                                             policy_kind):
    """beta = 1 (every action the expert's), or a policy that always stops with the false-stop override:
    either way the expert leads, so the labelled trajectory is the demonstration, input for input."""
    from agents.feature_cache import FeatureCache, build_feature_cache, write_feature_cache
    from cnav_sapien.demos import load_stage

    monkeypatch.setenv("CNAV_DATA", str(tiny_demo_root))
    demos = list(load_stage("hm3d", "tiny", 1, library="procedural", noise=0.0).iter_trajectories())[:2]
    episodes = get_episodes("hm3d", 1, "train", "tiny", library="procedural")
    played = [episodes[int(t["episode_index"][0])] for t in demos]
    if policy_kind == "expert_mixture":
        policy, labels = make_policy("bev", TINY_POLICY), OnPolicyLabels(beta=1.0)
    else:
        policy, labels = AlwaysStop(), OnPolicyLabels(beta=0.0)
    records, trajectories, *_ = collect_on_policy(policy, backbones, played, split="hm3d", preset="tiny",
                                                 labels=labels, expert="shortest", max_steps=100,
                                                 library="procedural", progress=False)
    assert all(r.success for r in records)
    build_feature_cache(demos, backbones, tmp_path / "demo_cache", with_bev=True)
    demo_cache = FeatureCache(tmp_path / "demo_cache")
    write_feature_cache(on_policy_pieces(trajectories, 1), tmp_path / "on_policy",
                        backbone="test", with_bev=True)
    on_policy = FeatureCache(tmp_path / "on_policy")
    for i, demo in enumerate(demos):
        got, want = on_policy.trajectory(i), demo_cache.trajectory(i)
        assert torch.equal(got["action"], demo["expert_action"].reshape(-1))
        assert set(got.keys()) == set(want.keys())
        for key in want.keys():
            if key == "traj_id":
                continue
            torch.testing.assert_close(got[key].as_subclass(torch.Tensor), want[key].as_subclass(torch.Tensor),
                                       rtol=0, atol=1e-4, msg=key)
        assert int(got["traj_id"][0]) >= 100_000_000  # apart from the demonstrations' ids
    stats = on_policy_stats(records, trajectories)
    assert stats["success"] == 2 and stats["steps"] == sum(t.shape[0] for t in demos)
    if policy_kind == "always_stop":  # every step but the last was a false stop the expert overrode
        assert stats["false_stops_overridden"] == stats["steps"] - 2 and stats["episodes_with_false_stop"] == 2


def test_without_the_override_a_false_stop_ends_the_episode(backbones, tiny_demo_root, monkeypatch):
    monkeypatch.setenv("CNAV_DATA", str(tiny_demo_root))
    episodes = get_episodes("hm3d", 1, "train", "tiny", library="procedural")[:2]
    records, trajectories, *_ = collect_on_policy(
        AlwaysStop(), backbones, episodes, split="hm3d", preset="tiny",
        labels=OnPolicyLabels(continue_on_false_stop=False), expert="shortest", max_steps=100,
        library="procedural", progress=False)
    assert [r.steps for r in records] == [1, 1] and not any(r.success for r in records)
    assert [t.shape[0] for t in trajectories] == [1, 1]
    assert all(int(t["action"][0]) != STOP and int(t["policy_action"][0]) == STOP for t in trajectories)


def test_worker_processes_return_the_same_trajectories(backbones):
    """Trajectories come back from spawned workers (as numpy arrays) equal to those of one process."""
    torch.manual_seed(1)
    policy = make_policy("bev", TINY_POLICY).eval()
    with torch.no_grad():
        policy.decoder.head.bias[STOP] = -30.0  # walks (never stops by itself) for max_steps
    episodes = get_episodes("hm3d", 1, "train", "tiny", library="procedural")[:5]
    runs = [collect_on_policy(policy, backbones, episodes, split="hm3d", preset="tiny", labels=OnPolicyLabels(),
                              expert="shortest", max_steps=6, workers=w, library="procedural", progress=False)
            for w in (1, 2)]
    (records_1, trajectories_1, *_), (records_2, trajectories_2, *_) = runs
    for run in runs:  # each worker's time per phase comes back and adds up to its steps
        assert run.timing["steps"] == sum(r.steps for r in run.records) == 5 * 6
        assert run.timing["total"] > 0 and all(run.timing[k] >= 0 for k in ("reset", "encode", "policy", "env_step"))
    assert [r.to_json() for r in records_1] == [r.to_json() for r in records_2]
    assert [t.shape[0] for t in trajectories_1] == [r.steps for r in records_1]
    for a, b in zip(trajectories_1, trajectories_2, strict=True):
        assert set(a.keys()) == set(b.keys())
        for key in a.keys():
            assert torch.equal(a[key], b[key]), key


def test_rollout_recolor_gives_the_collection_houses_random_colours(backbones):
    """`recolor_objects` reaches the envs the policy is rolled out in: the same walk in the same house, with
    every object recoloured, records other RGB features (same actions, same depth), without changing the
    house itself."""
    torch.manual_seed(1)
    policy = make_policy("rnn", TINY_POLICY).eval()
    with torch.no_grad():
        policy.decoder.head.bias[STOP] = -30.0  # walks for max_steps
    episodes = get_episodes("hm3d", 1, "train", "tiny", library="procedural")[:1]
    runs = [collect_on_policy(policy, backbones, episodes, split="hm3d", preset="tiny", labels=OnPolicyLabels(beta=1.0),
                              expert="shortest", max_steps=8, library="procedural", progress=False,
                              recolor_objects=p) for p in (0.0, 1.0)]
    (plain,), (recoloured,) = (run.trajectories for run in runs)
    assert torch.equal(plain["action"], recoloured["action"])  # the expert leads (beta 1): the same walk
    assert torch.equal(plain["depth_feat"], recoloured["depth_feat"])  # the same geometry
    assert not torch.allclose(plain["rgb_feat"], recoloured["rgb_feat"])  # other colours


def test_run_dagger_trains_evaluates_resumes_and_refuses_other_configs(backbones, tiny_demo_root, tmp_path,
                                                                      monkeypatch):
    from agents.backbones import save_backbones
    from agents.bc import load_policy, save_policy
    from agents.dagger import DaggerConfig, _prepare_dir, format_dagger_table, run_dagger

    monkeypatch.setenv("CNAV_DATA", str(tiny_demo_root))
    save_backbones(tmp_path / "backbones", backbones)
    torch.manual_seed(0)
    start = make_policy("rnn", TINY_POLICY)
    save_policy(tmp_path / "start.pt", start)
    cfg = DaggerConfig(checkpoint=str(tmp_path / "start.pt"), preset="tiny", library="procedural",
                       backbones=str(tmp_path / "backbones"), demo_noise=0.0, episodes_per_category=1,
                       max_steps=15, epochs=1, batch_size=4, eval_episodes_per_category=1, decoding="sample",
                       out=str(tmp_path / "run"))
    summary = run_dagger(cfg, progress=False)
    (row,) = summary["rounds"]
    demo_trajectories = 24  # 8 per category, three categories
    assert row["train_trajectories"] == demo_trajectories + 3
    assert row["collection"]["episodes"] == 3 and 3 <= row["collection"]["steps"] <= 45
    assert row["evaluation"]["house_range"] == "val" and len(row["evaluation"]["episodes"]) == 3
    assert row["evaluation"]["decoding"] == "sample"  # the round's evaluation decodes as asked
    trained = load_policy(tmp_path / "run" / "round_1" / "policy.pt")
    assert any(not torch.equal(a, b) for a, b in zip(trained.state_dict().values(), start.state_dict().values(),
                                                        strict=True))
    assert "round" in format_dagger_table(summary)
    # a finished round is not redone: resuming returns the stored round without rolling anything out
    monkeypatch.setattr("agents.dagger.collect_on_policy", lambda *a, **k: pytest.fail("collected again"))
    again = run_dagger(cfg, progress=False)
    assert json.dumps(again["rounds"]) == json.dumps(summary["rounds"])
    # asking for more rounds extends the run; so does a folder written when `rounds` was part of its identity
    assert _prepare_dir(DaggerConfig(**{**cfg.__dict__, "rounds": 3})) == tmp_path / "run"
    # ... trained as long as asked (epochs apply to the rounds still to run; each round records its own)
    assert row["epochs"] == 1 and row["train_steps"] == 1 * math.ceil(row["train_trajectories"] / 4)
    assert _prepare_dir(DaggerConfig(**{**cfg.__dict__, "rounds": 2, "epochs": 3})) == tmp_path / "run"
    config_path = tmp_path / "run" / "config.json"
    config_path.write_text(json.dumps({**json.loads(config_path.read_text()), "rounds": 1}))
    assert _prepare_dir(DaggerConfig(**{**cfg.__dict__, "rounds": 2})) == tmp_path / "run"
    with pytest.raises(DaggerError, match="beta"):
        run_dagger(DaggerConfig(**{**cfg.__dict__, "beta": 0.5}), progress=False)
    # another decoding is another run (its rounds' evaluations would not compare) ...
    with pytest.raises(DaggerError, match="decoding"):
        _prepare_dir(DaggerConfig(**{**cfg.__dict__, "decoding": "greedy"}))
    # ... except a folder written before the decoding options existed: it was evaluated greedily
    stored = json.loads(config_path.read_text())
    config_path.write_text(json.dumps({k: v for k, v in stored.items() if k not in cfg.decoding_kwargs()}))
    assert _prepare_dir(DaggerConfig(**{**cfg.__dict__, "decoding": "greedy"})) == tmp_path / "run"
    # bad decoding options are one line before any work: a stop gate needs the goal detector of goal cues
    for bad, message in (({"decoding": "beam"}, "decoding must be"), ({"stop_gate": 0.3}, "needs a policy with goal"),
                         ({"rollout_recolor": 1.5}, r"rollout_recolor must be in \[0, 1\]")):
        with pytest.raises(ValueError, match=message):
            run_dagger(DaggerConfig(**{**cfg.__dict__, **bad, "out": str(tmp_path / "other")}), progress=False)
    assert not (tmp_path / "other").exists()

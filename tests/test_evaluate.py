"""Closed-loop evaluation: sane per-category metrics, workers=2 equal to workers=1, baselines, the expert
oracle at SR 100 (validates the loop), videos and top-down pictures, and the CLI's one-line errors."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tiny_models import TINY_POLICY, random_heads, tiny_backbone_config

from agents.backbones import save_backbones, small_backbones
from agents.baselines import BaselineError, ExpertPolicy, ForwardUntilBlockedPolicy, RandomPolicy, make_baseline
from agents.bc import load_policy, save_policy
from agents.config import DecodingOptions
from agents.evaluation import EvalResult, EvaluationError, evaluate_policy, format_table
from agents.evaluation.episodes import resolve_stages
from agents.policy import PolicyConfig
from agents.registry import make_policy
from cnav_sapien.constants import STOP

ROOT = Path(__file__).resolve().parent.parent
IMAGE = 32
TINY_BACKBONES = tiny_backbone_config(IMAGE)


@pytest.fixture(scope="module")
def backbones():
    torch.manual_seed(0)
    return small_backbones(TINY_BACKBONES).eval().requires_grad_(False)


def walking_policy(arch: str):
    """A random tiny policy that rarely stops, so episodes run to max_steps with varied actions."""
    torch.manual_seed(1)
    policy = make_policy(arch, TINY_POLICY)
    with torch.no_grad():
        policy.decoder.head.bias[STOP] = -30.0
    return policy


def test_resolve_stages():
    assert resolve_stages("hm3d", ["toilet", "bed"], None) == ([1, 2], ["bed", "toilet"])
    assert resolve_stages("hm3d", None, [2]) == ([2], ["toilet"])
    with pytest.raises(EvaluationError, match="not in split 'hm3d'"):
        resolve_stages("hm3d", ["sink"], None)
    with pytest.raises(EvaluationError, match="not introduced by stages"):
        resolve_stages("hm3d", ["sofa"], [1])


def test_policy_evaluation_metrics_are_sane(backbones, tmp_path):
    policy = walking_policy("transformer")
    result = evaluate_policy(policy, backbones, split="hm3d", preset="tiny", categories=["bed", "toilet"],
                             max_steps=12, episodes_limit=2, image_size=IMAGE, progress=False, batch_envs=3,
                             video_dir=tmp_path / "videos", topdown_dir=tmp_path / "topdown")
    assert result.stages == [1, 2] and list(result.per_category) == ["bed", "toilet"]
    assert len(result.episodes) == 4 and all(1 <= e.steps <= 12 for e in result.episodes)
    for category, m in result.per_category.items():
        rows = [e for e in result.episodes if e.category == category]
        assert m["episodes"] == len(rows) == 2
        assert math.isclose(m["sr"], 100 * sum(e.success for e in rows) / len(rows))
        assert 0.0 <= m["spl"] <= m["sr"] <= 100.0 and 0.0 <= m["soft_spl"] <= 100.0
    assert math.isclose(result.sr, sum(m["sr"] for m in result.per_category.values()) / 2)
    assert result.steps == sum(e.steps for e in result.episodes)
    doc = json.loads(json.dumps(result.to_json(), allow_nan=False))
    assert EvalResult.from_json(doc) == result
    assert all(Path(p).stat().st_size > 0 for p in result.videos + result.topdowns)
    assert len(result.videos) == len(result.topdowns) == 4
    assert policy.training  # restored after evaluation
    assert all(e.goal_visible is None and e.goal_distance is None for e in result.episodes)  # no detector


def cue_policy(stop_bias: float = 0.0):
    """A tiny rnn with goal cues whose detector has random (but fitted) heads."""
    from dataclasses import replace

    torch.manual_seed(1)
    policy = make_policy("rnn", replace(TINY_POLICY, goal_cues=True))
    policy.encoder.goal_detector.load_heads(random_heads(TINY_POLICY.rgb_dim, TINY_POLICY.depth_dim))
    with torch.no_grad():
        policy.decoder.head.bias[STOP] = stop_bias
    return policy


def test_stop_gate_takes_stop_only_where_the_goal_detector_sees_the_goal(backbones):
    """A policy that wants to stop at once: with its detector sure the goal is in view the gate lets it stop;
    with the detector sure it is not, the gate makes it walk to max_steps. A gate on a policy without goal
    cues, or outside [0, 1), is one line (also from a run config, before any work)."""
    from agents.training import TrainingError, check_training_options
    from continual.runner import RunConfig

    policy = cue_policy(stop_bias=30.0)
    kwargs = dict(split="hm3d", preset="tiny", categories=["bed"], max_steps=5, episodes_limit=2, image_size=IMAGE,
                  progress=False, batch_envs=2, decoding_options=DecodingOptions(stop_gate=0.5))
    detector = policy.encoder.goal_detector
    with torch.no_grad():
        detector.visible_bias.fill_(40.0)  # p(visible) ~ 1 whatever the frame
    seen = evaluate_policy(policy, backbones, **kwargs)
    assert all(e.called_stop and e.steps == 1 and e.goal_visible > 0.5 for e in seen.episodes)
    with torch.no_grad():
        detector.visible_bias.fill_(-40.0)  # p(visible) ~ 0
    unseen = evaluate_policy(policy, backbones, **kwargs)
    assert all(not e.called_stop and e.steps == 5 and e.goal_visible < 0.5 for e in unseen.episodes)
    assert unseen.stop_gate == 0.5 and "goal detector sees the goal (p >= 0.5)" in format_table(unseen)
    with pytest.raises(EvaluationError, match="needs a policy with goal cues"):
        evaluate_policy(walking_policy("rnn"), backbones, **kwargs)
    with pytest.raises(EvaluationError, match=r"stop gate must be in \[0, 1\)"):
        evaluate_policy(policy, backbones, **{**kwargs, "decoding_options": DecodingOptions(stop_gate=1.0)})
    with pytest.raises(TrainingError, match="needs a policy with goal cues"):
        check_training_options(RunConfig(stop_gate=0.3))
    assert "stop_gate" not in RunConfig().identity() and RunConfig(stop_gate=0.3).identity()["stop_gate"] == 0.3


def test_stop_distance_takes_stop_only_where_the_goal_detector_puts_the_goal_near(backbones):
    """The distance gate: with the detector's distance estimate 0.5 m a policy that wants to stop stops at
    once under a 1 m gate; at 8 m it walks to max_steps. Off (0) it never overrides; negative is one line; a
    policy without goal cues is refused (also from a run config, before any work)."""
    from agents.training import TrainingError, check_training_options
    from continual.runner import RunConfig

    policy = cue_policy(stop_bias=30.0)
    kwargs = dict(split="hm3d", preset="tiny", categories=["bed"], max_steps=5, episodes_limit=2, image_size=IMAGE,
                  progress=False, batch_envs=2, decoding_options=DecodingOptions(stop_distance=1.0))
    detector = policy.encoder.goal_detector
    with torch.no_grad():
        detector.distance_weight.zero_()
        detector.distance_bias.fill_(0.5)  # 0.5 m whatever the frame
    near = evaluate_policy(policy, backbones, **kwargs)
    assert all(e.called_stop and e.steps == 1 and e.goal_distance < 1.0 for e in near.episodes)
    with torch.no_grad():
        detector.distance_bias.fill_(8.0)
    far = evaluate_policy(policy, backbones, **kwargs)
    assert all(not e.called_stop and e.steps == 5 and e.goal_distance > 1.0 for e in far.episodes)
    assert far.stop_distance == 1.0 and "puts the goal within 1 m" in format_table(far)
    off = evaluate_policy(policy, backbones, **{**kwargs, "decoding_options": DecodingOptions()})
    assert all(e.called_stop and e.steps == 1 for e in off.episodes)
    with pytest.raises(EvaluationError, match="needs a policy with goal cues"):
        evaluate_policy(walking_policy("rnn"), backbones, **kwargs)
    with pytest.raises(EvaluationError, match="stop distance must be a number of metres >= 0"):
        evaluate_policy(policy, backbones, **{**kwargs, "decoding_options": DecodingOptions(stop_distance=-1.0)})
    with pytest.raises(TrainingError, match="needs a policy with goal cues"):
        check_training_options(RunConfig(stop_distance=1.5))
    assert "stop_distance" not in RunConfig().identity()
    assert RunConfig(stop_distance=1.5).identity()["stop_distance"] == 1.5


def test_stop_approach_walks_forward_where_the_goal_detector_puts_the_goal_far(backbones):
    """The approach: a policy that wants to stop at once, its detector putting the goal 8 m away, walks
    forward APPROACH_STEPS steps (counted in each record, the path longer than none) and then stops; at 0.5 m
    it stops at once. Off (0) it never overrides; negative, together with a stop distance, or on a policy
    without goal cues is one line (also from a run config, before any work)."""
    from agents.evaluation.rollout import APPROACH_STEPS
    from agents.training import TrainingError, check_training_options
    from continual.runner import RunConfig

    policy = cue_policy(stop_bias=30.0)
    kwargs = dict(split="hm3d", preset="tiny", categories=["bed"], max_steps=APPROACH_STEPS + 5, episodes_limit=2,
                  image_size=IMAGE, progress=False, batch_envs=2,
                  decoding_options=DecodingOptions(stop_approach=1.0))
    detector = policy.encoder.goal_detector
    with torch.no_grad():
        detector.distance_weight.zero_()
        detector.distance_bias.fill_(8.0)  # 8 m whatever the frame
    far = evaluate_policy(policy, backbones, **kwargs)
    assert all(e.called_stop and e.steps == APPROACH_STEPS + 1 and e.approach_steps == APPROACH_STEPS
               for e in far.episodes)
    assert any(e.path_length > 0 for e in far.episodes)
    assert far.stop_approach == 1.0 and "walks forward first" in format_table(far)
    with torch.no_grad():
        detector.distance_bias.fill_(0.5)
    near = evaluate_policy(policy, backbones, **kwargs)
    assert all(e.called_stop and e.steps == 1 and e.approach_steps == 0 for e in near.episodes)
    with torch.no_grad():
        detector.distance_bias.fill_(8.0)
    off = evaluate_policy(policy, backbones, **{**kwargs, "decoding_options": DecodingOptions()})
    assert all(e.called_stop and e.steps == 1 and e.approach_steps == 0 for e in off.episodes)
    with pytest.raises(EvaluationError, match="needs a policy with goal cues"):
        evaluate_policy(walking_policy("rnn"), backbones, **kwargs)
    with pytest.raises(EvaluationError, match="stop approach must be a number of metres >= 0"):
        evaluate_policy(policy, backbones, **{**kwargs, "decoding_options": DecodingOptions(stop_approach=-1.0)})
    with pytest.raises(EvaluationError, match="choose one of stop distance, stop approach and stop walk"):
        both = DecodingOptions(stop_approach=1.0, stop_distance=1.0)
        evaluate_policy(policy, backbones, **{**kwargs, "decoding_options": both})
    with pytest.raises(TrainingError, match="needs a policy with goal cues"):
        check_training_options(RunConfig(stop_approach=1.5))
    assert "stop_approach" not in RunConfig().identity()
    assert RunConfig(stop_approach=1.5).identity()["stop_approach"] == 1.5


def test_stop_walk_walks_to_the_goal_spot_on_the_agents_map_then_stops(backbones):
    """The walk: a policy that wants to stop at once, its detector putting the goal 2 m away, walks on its own
    map before it stops in some episodes (each record counts its `walk_steps`; every episode ends in a stop,
    one step after its walk); with a reach farther than any spot of the tiny house it stops at once (off,
    0, is the stop approach test's case). Negative, together with another stop rule, or on a policy without
    goal cues is one line (also from a run config, before any work)."""
    from agents.stop_walk import WALK_STEPS
    from agents.training import TrainingError, check_training_options
    from continual.runner import RunConfig

    policy = cue_policy(stop_bias=30.0)
    kwargs = dict(split="hm3d", preset="tiny", categories=["bed"], max_steps=WALK_STEPS + 5,
                  episodes_limit=2, image_size=IMAGE, progress=False, batch_envs=2,
                  decoding_options=DecodingOptions(stop_walk=0.8))
    detector = policy.encoder.goal_detector
    with torch.no_grad():
        detector.distance_weight.zero_()
        detector.distance_bias.fill_(2.0)
    far = evaluate_policy(policy, backbones, **kwargs)
    assert all(e.called_stop and e.steps == e.walk_steps + 1 for e in far.episodes)
    assert any(e.walk_steps > 0 and e.path_length > 0 for e in far.episodes)
    assert far.stop_walk == 0.8 and "walks there on the agent's map first" in format_table(far)
    near = evaluate_policy(policy, backbones, **{**kwargs, "decoding_options": DecodingOptions(stop_walk=6.0)})
    assert all(e.called_stop and e.steps == 1 and e.walk_steps == 0 for e in near.episodes)
    with pytest.raises(EvaluationError, match="needs a policy with goal cues"):
        evaluate_policy(walking_policy("rnn"), backbones, **kwargs)
    with pytest.raises(EvaluationError, match="stop walk must be a number of metres >= 0"):
        evaluate_policy(policy, backbones, **{**kwargs, "decoding_options": DecodingOptions(stop_walk=-1.0)})
    with pytest.raises(EvaluationError, match="choose one of stop distance, stop approach and stop walk"):
        both = DecodingOptions(stop_walk=0.8, stop_approach=1.0)
        evaluate_policy(policy, backbones, **{**kwargs, "decoding_options": both})
    with pytest.raises(TrainingError, match="needs a policy with goal cues"):
        check_training_options(RunConfig(stop_walk=0.8))
    assert "stop_walk" not in RunConfig().identity()
    assert RunConfig(stop_walk=0.8).identity()["stop_walk"] == 0.8


def test_an_approach_once_started_walks_until_the_goal_is_near_or_the_steps_are_spent():
    """`EpisodeRunner._approach` row by row: a stop with the goal far starts an approach (forward); while it
    lasts the policy's own action is overridden (forward), it ends in stop once the detector puts the goal
    near or after APPROACH_STEPS forward steps; rows not approaching keep the policy's action, a near stop
    stands."""
    from types import SimpleNamespace

    from agents.evaluation.rollout import APPROACH_STEPS, EpisodeRunner
    from cnav_sapien.constants import MOVE_FORWARD, TURN_LEFT

    runner = SimpleNamespace(decoding=DecodingOptions(stop_approach=1.0))
    actions = [STOP, TURN_LEFT, TURN_LEFT, STOP, TURN_LEFT, STOP]
    distances = [3.0, 3.0, 0.5, 0.5, 3.0, 3.0]
    approached = [0, 4, 4, 0, 0, APPROACH_STEPS]
    EpisodeRunner._approach(runner, actions, ([0.9] * 6, distances), list(range(6)), approached)
    assert actions == [MOVE_FORWARD, MOVE_FORWARD, STOP, STOP, TURN_LEFT, STOP]
    assert approached == [1, 5, 4, 0, 0, APPROACH_STEPS]
    off = [STOP]
    EpisodeRunner._approach(SimpleNamespace(decoding=DecodingOptions()), off, ([0.9], [3.0]), [0], [0])
    assert off == [STOP]


def test_goal_cue_policies_record_what_their_detector_saw_at_the_last_action(backbones):
    """A policy with goal cues records its detector's p(visible) and distance for the goal at its last action
    (why a false stop happened: with or without the goal in view); both survive the workers' JSON."""
    policy = cue_policy()
    kwargs = dict(split="hm3d", preset="tiny", categories=["bed"], max_steps=4, episodes_limit=2, image_size=IMAGE,
                  progress=False, batch_envs=2)
    one = evaluate_policy(policy, backbones, **kwargs)
    assert all(0.0 <= e.goal_visible <= 1.0 and 0.0 <= e.goal_distance <= 10.0 for e in one.episodes)
    assert len({e.goal_visible for e in one.episodes}) == 2  # per episode, from its own last frame
    two = evaluate_policy(policy, backbones, workers=2, **kwargs)
    assert [e.to_json() for e in two.episodes] == [e.to_json() for e in one.episodes]


def test_workers_equal_one_worker(backbones):
    policy = walking_policy("bev")  # covers the BEV map and the state-dict transfer
    kwargs = dict(split="hm3d", preset="tiny", categories=["bed", "toilet"], max_steps=8, episodes_limit=2,
                  image_size=IMAGE, progress=False, batch_envs=2)
    one = evaluate_policy(policy, backbones, workers=1, **kwargs)
    two = evaluate_policy(policy, backbones, workers=2, **kwargs)
    assert [e.to_json() for e in one.episodes] == [e.to_json() for e in two.episodes]
    assert one.per_category == two.per_category


def test_workers_take_groups_from_a_shared_queue_as_they_finish():
    """A worker plays the groups the queue hands it, in that order, until the "no more" marker: a worker
    with long groups takes fewer, instead of a fixed block each."""
    import queue

    from agents.evaluation.rollout import run_groups

    class Runner:
        trajectories: list = []

        def run_group(self, indices, episodes, seeds):
            return [f"record {i}" for i in indices]

    todo = queue.Queue()
    for g in (2, 0, None, 1):
        todo.put(g)
    played = []
    run_groups(Runner(), iter(todo.get, None), [[0, 1], [2, 3], [4]], list(range(5)), [0] * 5,
               lambda i, record, traj: played.append((i, record, traj)))
    assert played == [(4, "record 4", None), (0, "record 0", None), (1, "record 1", None)]
    assert todo.get() == 1  # what this worker left is there for the next one


def test_sampled_decoding_is_seeded_per_episode(backbones):
    """decoding="sample" draws each episode's actions from its own generator: the same episodes whatever the
    batching or number of workers, other episodes for another seed, and not the greedy ones."""
    policy = walking_policy("rnn")
    kwargs = dict(split="hm3d", preset="tiny", categories=["bed", "toilet"], max_steps=10, episodes_limit=2,
                  image_size=IMAGE, progress=False)
    sample = DecodingOptions(decoding="sample", temperature=5.0)
    runs = [evaluate_policy(policy, backbones, decoding_options=sample, **kwargs, **extra)
            for extra in ({"batch_envs": 1}, {"batch_envs": 3, "workers": 2}, {"batch_envs": 2, "seed": 7})]
    greedy = evaluate_policy(policy, backbones, batch_envs=2, **kwargs)
    episodes = [[(e.path_length, e.distance_to_goal) for e in r.episodes] for r in (*runs, greedy)]
    assert episodes[0] == episodes[1]
    assert episodes[0] != episodes[2] and episodes[0] != episodes[3]
    assert runs[0].decoding == "sample" and runs[0].temperature == 5.0 and greedy.decoding == "greedy"
    assert "sampled actions at temperature 5" in format_table(runs[0])
    for bad, message in ((DecodingOptions(decoding="beam"), "decoding must be one of greedy, sample"),
                         (DecodingOptions(decoding="sample", temperature=0.0), "temperature must be > 0")):
        with pytest.raises(EvaluationError, match=message):
            evaluate_policy(policy, backbones, batch_envs=1, decoding_options=bad, **kwargs)


def test_stop_threshold_overrides_unsure_stops(backbones):
    """A policy that prefers `stop` ends at its first action, with p(stop) recorded; a stop threshold above
    that probability makes it choose another action and walk to max_steps; a bad threshold is one line."""
    torch.manual_seed(1)
    policy = make_policy("transformer", TINY_POLICY)
    with torch.no_grad():
        policy.decoder.head.bias[STOP] = 4.0  # stop is the argmax, p(stop) about 0.9 but never 1
    kwargs = dict(split="hm3d", preset="tiny", categories=["bed"], max_steps=6, episodes_limit=2, image_size=IMAGE,
                  progress=False, batch_envs=2)
    free = evaluate_policy(policy, backbones, **kwargs)
    assert all(e.called_stop and e.steps == 1 and 0.5 < e.stop_prob < 0.9999 for e in free.episodes)
    held = evaluate_policy(policy, backbones, decoding_options=DecodingOptions(stop_threshold=0.9999), **kwargs)
    assert all(not e.called_stop and e.steps == 6 and e.stop_prob < 0.9999 for e in held.episodes)
    assert held.stop_threshold == 0.9999 and "stop only at p(stop) >= 0.9999" in format_table(held)
    for bad in (-0.1, 1.0):
        with pytest.raises(EvaluationError, match=r"stop threshold must be in \[0, 1\)"):
            evaluate_policy(policy, backbones, decoding_options=DecodingOptions(stop_threshold=bad), **kwargs)


def test_baselines_run_and_do_not_depend_on_batching():
    kwargs = dict(split="hm3d", preset="tiny", categories=["chair"], stages=[1], max_steps=25, image_size=IMAGE,
                  progress=False, seed=3)
    a = evaluate_policy(RandomPolicy(seed=0, stop_prob=0.1), None, batch_envs=1, **kwargs)
    b = evaluate_policy(RandomPolicy(seed=0, stop_prob=0.1), None, batch_envs=3, **kwargs)
    assert [e.to_json() for e in a.episodes] == [e.to_json() for e in b.episodes]
    assert any(e.called_stop for e in a.episodes) and 0.0 <= a.sr <= 100.0
    forward = evaluate_policy(ForwardUntilBlockedPolicy(seed=0), None, **kwargs)
    assert all(e.steps == 25 and not e.called_stop and not e.success for e in forward.episodes)
    assert forward.sr == 0.0 and forward.per_category["chair"]["episodes"] == 3
    assert any(e.path_length > 0 for e in forward.episodes)


def test_train_house_range_plays_the_demonstration_episodes():
    """house_range="train" plays the train houses' episodes (a fitting check); anything else is refused."""
    from cnav_sapien.episodes import get_episodes

    kwargs = dict(split="hm3d", preset="tiny", categories=["chair"], stages=[1], max_steps=5, image_size=IMAGE,
                  progress=False, episodes_limit=2)
    result = evaluate_policy(ForwardUntilBlockedPolicy(seed=0), None, house_range="train", **kwargs)
    train = [e for e in get_episodes("hm3d", 1, "train", "tiny") if e.goal_category == "chair"][:2]
    assert [r.episode_id for r in result.episodes] == [e.episode_id for e in train]
    assert all(r.house_seed < 100_000 for r in result.episodes)  # the train seed range
    assert result.house_range == "train" and "TRAIN" in format_table(result)
    with pytest.raises(EvaluationError, match="house_range must be one of eval, val, val_unseen, train"):
        evaluate_policy(ForwardUntilBlockedPolicy(seed=0), None, house_range="pretrain", **kwargs)


def _play_one_chair_episode_per_house(house_range: str):
    kwargs = dict(split="hm3d", preset="tiny", categories=["chair"], stages=[1], max_steps=3, image_size=IMAGE,
                  progress=False, episodes_limit=1)
    return evaluate_policy(ForwardUntilBlockedPolicy(seed=0), None, house_range=house_range, **kwargs)


def _furniture_models(*house_ranges: str) -> set[str]:
    """Every furniture model in the tiny preset's houses of `house_ranges`."""
    from cnav_sapien.episodes import house_seeds
    from cnav_sapien.presets import get_preset
    from cnav_sapien.scenes.generator import generate_house

    p = get_preset("tiny")
    return {o.model_id for r in house_ranges for s in house_seeds(p, r)
            for o in generate_house(s, p.house, p.library).objects}


def test_val_house_range_uses_unseen_houses_with_train_models():
    """house_range="val": houses of their own seed range (never trained or evaluated on), furnished with the
    train furniture models, so settings can be chosen without looking at the eval houses."""
    result = _play_one_chair_episode_per_house("val")
    assert result.house_range == "val" and "VALIDATION" in format_table(result)
    assert all(3_000_000 <= r.house_seed < 3_100_000 for r in result.episodes)
    val_models = _furniture_models("val")
    assert val_models and not val_models & (_furniture_models("eval") - _furniture_models("train"))


def test_val_unseen_house_range_uses_unseen_houses_with_the_eval_models():
    """house_range="val_unseen": houses of their own seed range, furnished like the eval houses (with the
    furniture models training never sees), so that a setting depending on recognising unseen models can be
    chosen without the eval houses."""
    result = _play_one_chair_episode_per_house("val_unseen")
    assert result.house_range == "val_unseen" and "eval houses' furniture models" in format_table(result)
    assert all(4_000_000 <= r.house_seed < 4_100_000 for r in result.episodes)
    unseen, eval_models = _furniture_models("val_unseen"), _furniture_models("eval")
    train_models = _furniture_models("train", "val")
    assert unseen & (eval_models - train_models)  # shares the eval-only models ...
    assert not unseen & (train_models - eval_models)  # ... and none of the train-only ones


def test_forward_until_blocked_turns_when_blocked():
    policy = ForwardUntilBlockedPolicy(seed=0, max_turns=3, stop_after=4)
    state = policy.initial_state(1)
    obs = {"gps": torch.zeros(1, 2), "prev_action": torch.tensor([6]), "episode_seed": torch.tensor([7])}
    logits, state = policy.act(obs, state)
    assert int(logits.argmax(-1)) == 1  # move_forward
    obs = {**obs, "prev_action": torch.tensor([1])}  # gps unchanged after a forward move: blocked
    logits, state = policy.act(obs, state)
    assert int(logits.argmax(-1)) in (2, 3)
    for _ in range(3):
        logits, state = policy.act(obs, state)
    assert int(logits.argmax(-1)) == STOP  # the action after stop_after = 4 others
    with pytest.raises(BaselineError, match="unknown baseline 'walk'"):
        make_baseline("walk")


def test_expert_oracle_gets_sr_100():
    result = evaluate_policy(ExpertPolicy(), None, split="hm3d", preset="tiny", categories=None, stages=[1],
                             max_steps=500, image_size=IMAGE, progress=False)
    assert len(result.episodes) == 9
    assert result.sr == 100.0 and all(m["sr"] == 100.0 for m in result.per_category.values())
    assert all(e.called_stop and e.distance_to_goal == 0.0 for e in result.episodes)
    assert 50.0 < result.spl <= 100.0


def test_mismatched_backbones_are_refused(backbones):
    policy = make_policy("rnn", PolicyConfig(rgb_dim=32, depth_dim=8, rnn_hidden=16))
    with pytest.raises(EvaluationError, match="rgb_dim 32, but the backbones give 16"):
        evaluate_policy(policy, backbones, split="hm3d", preset="tiny", categories=["bed"], progress=False)


def test_backbones_other_than_the_trained_ones_are_refused(backbones, tmp_path):
    """Same sizes, other weights: the checkpoint's recorded backbone id catches it (features would be foreign)."""
    from agents.feature_cache import backbone_id

    torch.manual_seed(123)
    other = small_backbones(TINY_BACKBONES).eval().requires_grad_(False)
    save_policy(tmp_path / "p.pt", walking_policy("rnn"), backbones_id=backbone_id(backbones))
    policy = load_policy(tmp_path / "p.pt")
    assert policy.backbones_id == backbone_id(backbones) != backbone_id(other)
    with pytest.raises(EvaluationError, match="trained on backbones .*pass the --backbones"):
        evaluate_policy(policy, other, split="hm3d", preset="tiny", categories=["bed"], progress=False)
    save_policy(tmp_path / "again.pt", policy)  # a loaded policy saved again keeps its backbones
    assert load_policy(tmp_path / "again.pt").backbones_id == backbone_id(backbones)
    save_policy(tmp_path / "old.pt", make_policy("rnn", TINY_POLICY))  # no record (older checkpoints): no check
    assert load_policy(tmp_path / "old.pt").backbones_id is None


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "evaluate_policy.py"), *args],
                          capture_output=True, text=True, timeout=600, cwd=ROOT)


def test_cli_checkpoint_json(backbones, tmp_path):
    from agents.feature_cache import backbone_id

    save_policy(tmp_path / "policy.pt", walking_policy("rnn"), backbones_id=backbone_id(backbones))
    save_backbones(tmp_path / "backbones", backbones)
    proc = _cli("--checkpoint", str(tmp_path / "policy.pt"), "--arch", "rnn", "--backbones",
                str(tmp_path / "backbones"), "--stages", "1", "--categories", "plant", "--max-steps", "5",
                "--episodes-limit", "1", "--image-size", str(IMAGE), "--json")
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(proc.stdout.strip().splitlines()[-1])
    assert doc["policy"] == "rnn" and list(doc["per_category"]) == ["plant"]
    assert doc["episodes"][0]["steps"] == 5


@pytest.mark.parametrize("args, message", [
    (["--baseline", "walk"], "error: unknown baseline 'walk'"),
    (["--checkpoint", "{bad}"], "is unreadable"),
    (["--checkpoint", "{bad}", "--arch", "rnnn"], "error: unknown arch 'rnnn'"),
    ([], "error: give exactly one of --checkpoint PATH, --ensemble PATH PATH [...] or --baseline NAME"),
])
def test_cli_errors_are_one_line(tmp_path, args, message):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    proc = _cli(*[a.replace("{bad}", str(bad)) for a in args])
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], proc.stderr


def test_outcome_counts_split_failures_into_false_stops_and_time_outs():
    from agents.evaluation.records import EpisodeRecord, format_outcomes, outcome_counts

    def record(success, called_stop, distance, steps):
        return EpisodeRecord(episode_id="e", category="bed", house_seed=1, success=success, spl=0.0, soft_spl=0.0,
                             steps=steps, distance_to_goal=distance, geodesic_distance=3.0, path_length=1.0,
                             called_stop=called_stop)

    records = [record(True, True, 0.5, 30), record(False, True, 2.0, 10), record(False, True, 4.0, 20),
               record(False, True, None, 40), record(False, False, 6.0, 500), record(False, True, 0.05, 30)]
    counts = outcome_counts(records)
    assert (counts["success"], counts["false_stop"], counts["timeout"], counts["near_miss"]) == (1, 4, 1, 1)
    assert math.isclose(counts["false_stop_mean_distance_m"], 6.05 / 3) and counts["false_stop_median_steps"] == 25.0
    assert format_outcomes(counts) == ("outcomes: 1 success, 4 false stops (2.0 m from the goal on average, "
                                       "median 25 steps; 1 under 0.5 m short), 1 time-outs of 6 episodes")
    assert outcome_counts([])["false_stop_mean_distance_m"] is None


class TeacherForced:
    """Wraps a policy: records its logits at every step of the evaluation loop but takes `actions` instead."""

    def __init__(self, policy, actions: list[int]):
        self.policy, self.actions, self.logits = policy, actions, []
        self.arch = policy.arch

    def parameters(self):
        return self.policy.parameters()

    def initial_state(self, batch_size: int):
        return self.policy.initial_state(batch_size)

    def act(self, step_obs, state):
        logits, state = self.policy.act(step_obs, state)
        self.logits.append(logits[0].clone())
        forced = torch.full_like(logits, -1e9)
        forced[:, self.actions[len(self.logits) - 1]] = 0.0
        return forced, state


@pytest.fixture(scope="module")
def tiny_demo_root(tmp_path_factory):
    """A data root holding tiny stage-1 demonstrations (procedural furniture), collected once for the module."""
    from cnav_sapien.demos import collect_demos

    root = tmp_path_factory.mktemp("replay_data")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CNAV_DATA", str(root))
        collect_demos("hm3d", "tiny", (1,), workers=1, library="procedural", progress=False)
    return root


@pytest.mark.parametrize("arch", ["rnn", "bev"])
def test_rollout_feeds_the_policy_what_training_fed_it(backbones, arch, tiny_demo_root, tmp_path, monkeypatch):
    """Replaying a demonstration through the evaluation loop (its train house, its actions forced) gives the
    policy exactly the inputs of that trajectory's cached training batch (frames, features, pose, previous
    actions, bev map): the step-by-step logits equal the sequence forward pass on the feature cache."""
    from agents.feature_cache import FeatureCache, build_feature_cache
    from cnav_sapien.demos import load_stage
    from cnav_sapien.episodes import get_episodes

    monkeypatch.setenv("CNAV_DATA", str(tiny_demo_root))
    traj = next(iter(load_stage("hm3d", "tiny", 1, library="procedural").iter_trajectories()))
    index = int(traj["episode_index"][0])
    episode = get_episodes("hm3d", 1, "train", "tiny", library="procedural")[index]
    assert index == 0  # the first train episode, so episodes_limit=1 of its category plays it
    build_feature_cache([traj], backbones, tmp_path / "features", with_bev=arch == "bev")
    batch = FeatureCache(tmp_path / "features").trajectory(0).unsqueeze(0)
    batch["mask"] = torch.ones(batch.shape, dtype=torch.bool)
    if arch == "bev":
        batch["bev_map"] = batch["bev_map"].float()
    policy = walking_policy(arch).eval()
    forced = TeacherForced(policy, traj["action"].tolist())
    result = evaluate_policy(forced, backbones, split="hm3d", preset="tiny", categories=[episode.goal_category],
                             stages=[1], episodes_limit=1, house_range="train", library="procedural",
                             progress=False)
    assert [r.episode_id for r in result.episodes] == [episode.episode_id]
    assert result.episodes[0].success and result.episodes[0].steps == traj.shape[0]
    with torch.no_grad():
        sequence = policy(batch)["logits"][0]
    torch.testing.assert_close(torch.stack(forced.logits), sequence, rtol=0, atol=1e-4)

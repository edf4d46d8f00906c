"""`train_single_stage` end to end on the tiny preset: a trained policy beats the random-action baseline.

Tiny houses, 24 demonstrations and a few hundred BC steps do not make a navigator, but they must make a
policy that gets closer to the goal than random actions on the same unseen-house episodes (SoftSPL), and
that succeeds at least as often; a broken encoder, loss or rollout fails this.
"""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest

from agents.single_stage import SingleStageConfig, train_single_stage
from agents.training import TrainingError


def test_tiny_train_and_eval_beats_random(tmp_path):
    cfg = SingleStageConfig(arch="rnn", preset="tiny", out=str(tmp_path), epochs=100,
                            max_train_steps=300)
    summary = train_single_stage(cfg, progress=False)
    rows = summary["results"]
    trained, random, forward = rows["rnn"], rows["random"], rows["forward"]

    def mean(row: dict, key: str) -> float:
        return sum(float(e[key]) for e in row["episodes"]) / len(row["episodes"])

    scores = {name: (mean(r, "success"), mean(r, "soft_spl")) for name, r in rows.items()}
    assert len(trained["episodes"]) == len(random["episodes"]) == len(forward["episodes"]) == 9, scores
    assert scores["rnn"][1] > 2 * scores["random"][1] + 0.02, scores  # SoftSPL: closer to the goal (0.19 vs 0.02)
    assert scores["rnn"][0] >= scores["random"][0], scores  # and succeeds at least as often
    saved = json.loads((tmp_path / "single__rnn__hm3d__stage1__tiny__0" / "summary.json").read_text())
    assert saved["train_steps"] == 300 and set(saved["results"]) == {"rnn", "random", "forward"}
    assert set(saved["train_final"]) == {"bc_loss", "loss"} and saved["train_final"]["loss"] > 0


def test_holdout_houses_pick_the_weights_by_held_out_loss(tmp_path):
    """--holdout-houses: the held-out house's demonstrations are not trained on; their BC loss is checked
    each `validate_every` steps and the summary names the chosen step."""
    cfg = SingleStageConfig(arch="rnn", preset="tiny", out=str(tmp_path), max_train_steps=20, baselines=False,
                            eval_episodes_per_category=1, holdout_houses=1, validate_every=5)
    summary = train_single_stage(cfg, progress=False)
    assert [v["step"] for v in summary["validation"]] == [5, 10, 15, 20]
    best = min(summary["validation"], key=lambda v: v["val_loss"])
    assert summary["best_step"] == best["step"] and summary["best_val_loss"] == best["val_loss"]
    assert len(summary["holdout_houses"]) == 1
    assert 0 < summary["trajectories"] < 24  # the held-out house's trajectories left the training set
    bad = SingleStageConfig(arch="rnn", preset="tiny", out=str(tmp_path), holdout_houses=3, baselines=False)
    with pytest.raises(TrainingError, match="holdout_houses must be between 1 and 2"):
        train_single_stage(bad, progress=False)


def test_stage_features_surfaces_the_collections_own_error_and_keeps_the_seed_race(monkeypatch):
    """A collection error reaches the user as it is (e.g. no disk room for the merge), not as a later
    "incomplete"; but where another run collected the stage meanwhile (its arguments refused), its demos are
    used; a run of training seed 1 collects with `DEMO_SEED`."""
    import agents.feature_cache as feature_cache
    import cnav_sapien.demos as demos_module
    from agents.training import stage_features
    from cnav_sapien.demos import DEMO_SEED, DemoError, DemoNotFoundError

    class Reached(Exception):
        pass

    def reached(backbones):  # the first step after the demonstrations are in hand
        raise Reached

    cfg = SimpleNamespace(demo_noise=0.0, demo_expert="shortest", split="hm3d", preset="tiny", collect_workers=1,
                          seed=1)
    collected: list[int] = []

    def collect(*args, **kwargs):
        collected.append(kwargs["seed"])
        raise DemoError("merging needs 9.9 GiB free on its disk, 0.0 GiB are")

    def never_loads(*args, **kwargs):
        raise DemoNotFoundError("incomplete")

    monkeypatch.setattr(demos_module, "collect_stage", collect)
    monkeypatch.setattr(demos_module, "load_stage", never_loads)
    monkeypatch.setattr(feature_cache, "backbone_id", reached)
    with pytest.raises(DemoError, match="GiB free on its disk"):
        stage_features(cfg, 1, backbones=None)
    loads = iter([DemoNotFoundError("missing"), object()])  # object(): another run's demonstrations

    def loads_after_the_race(*args, **kwargs):
        item = next(loads)
        if isinstance(item, Exception):
            raise item
        return item

    monkeypatch.setattr(demos_module, "load_stage", loads_after_the_race)
    with pytest.raises(Reached):  # past the collection's error, on to the features of the loaded demos
        stage_features(cfg, 1, backbones=None)
    assert collected == [DEMO_SEED, DEMO_SEED]  # the training seed (1) does not pick the demonstrations

"""95 % intervals (continual/intervals.py): Wilson and the bootstrap against scipy, known cases, pairing, seeds,
verdicts, and results.json with and without per-episode records."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
from scipy import stats

from continual.intervals import (
    FAILS,
    HOLDS,
    NOT_MEASURED,
    UNDECIDED,
    Bootstrap,
    Estimate,
    avg_statistic,
    format_ci,
    format_pm,
    last_statistic,
    shared_seeds,
    stage_statistic,
)
from continual.results import (
    ResultsError,
    RunResults,
    StageResult,
    attach_stage_episodes,
    load_results,
    save_results,
    validate_results,
)


def cell(category: str, success: list[int], spl: list[float] | None = None, *, records: bool = True) -> dict:
    spl = spl if spl is not None else [0.5 * s for s in success]
    out = {"sr": 100.0 * sum(success) / len(success), "spl": 100.0 * sum(spl) / len(spl), "episodes": len(success)}
    if records:
        out["per_episode"] = {"episode_id": [f"{category}-{i:03d}" for i in range(len(success))],
                              "success": list(success), "spl": list(spl)}
    return out


def one_stage_run(cells: dict[str, dict], *, seed: int = 0, method: str = "finetune") -> RunResults:
    stage = StageResult.from_eval(1, list(cells), list(cells), cells, 1.0)
    return RunResults(arch="rnn", method=method, split="hm3d", preset="tiny", seed=seed, stages=[stage]).finalize()


SUCCESS_14_OF_40 = [1] * 14 + [0] * 26


def test_category_sr_is_scipys_wilson_interval():
    run = one_stage_run({"bed": cell("bed", SUCCESS_14_OF_40)})
    ci = stats.binomtest(14, 40).proportion_ci(confidence_level=0.95, method="wilson")
    assert run.stages[0].per_category["bed"].sr_ci95 == [round(100 * ci.low, 1), round(100 * ci.high, 1)]
    old = one_stage_run({"bed": cell("bed", SUCCESS_14_OF_40, records=False)})  # from the counts alone
    assert old.stages[0].per_category["bed"].sr_ci95 == run.stages[0].per_category["bed"].sr_ci95


def test_bootstrap_agrees_with_scipy_percentile_bootstrap():
    """One category: the stage SR / SPL interval is the percentile bootstrap of a mean, as scipy's (up to
    resampling noise: 2,000 resamples, steps of 2.5 points)."""
    rng = np.random.default_rng(3)
    spl = [round(float(v), 4) if s else 0.0 for s, v in zip(SUCCESS_14_OF_40, rng.uniform(0.2, 1.0, 40), strict=True)]
    run = one_stage_run({"bed": cell("bed", SUCCESS_14_OF_40, spl)})
    for values, ours in ((SUCCESS_14_OF_40, run.stages[0].sr_ci95), (spl, run.stages[0].spl_ci95)):
        ref = stats.bootstrap((100.0 * np.array(values, dtype=float),), np.mean, n_resamples=20_000,
                              confidence_level=0.95, method="percentile", random_state=0).confidence_interval
        assert ours[0] == pytest.approx(ref.low, abs=2.6) and ours[1] == pytest.approx(ref.high, abs=2.6)
    assert run.stages[0].spl_ci95 == run.stages[0].per_category["bed"].spl_ci95  # the same draw


def test_known_cases_and_stratification():
    perfect = one_stage_run({"bed": cell("bed", [1] * 10)})
    assert perfect.avg.sr == 100.0 and perfect.avg.sr_ci95 == [100.0, 100.0]
    # stratified by category: every resample keeps 10 successes of bed and 0 of chair, so the mean stays 50
    split = one_stage_run({"bed": cell("bed", [1] * 10), "chair": cell("chair", [0] * 10)})
    assert split.stages[0].sr == 50.0 and split.stages[0].sr_ci95 == [50.0, 50.0]
    assert split.stages[0].per_category["chair"].sr_ci95 == [0.0, 27.8]  # Wilson 0 of 10


def test_intervals_are_seeded_and_do_not_depend_on_the_other_runs():
    a = one_stage_run({"bed": cell("bed", SUCCESS_14_OF_40)})
    b = one_stage_run({"bed": cell("bed", [1] * 30 + [0] * 10), "chair": cell("chair", [1, 0] * 20)}, method="cnav")
    alone = Bootstrap().estimate([a], avg_statistic("sr"))
    busy = Bootstrap()
    busy.estimate([b], avg_statistic("sr"))  # other draws first
    assert busy.estimate([a], avg_statistic("sr")) == alone
    assert alone.ci == a.avg.sr_ci95  # the table's interval is the one results.json holds
    assert not np.array_equal(Bootstrap(seed=1).replicates([a], avg_statistic("sr")),
                              Bootstrap().replicates([a], avg_statistic("sr")))


def test_differences_are_paired_by_episode():
    """Identical outcomes on the same episodes differ by exactly 0 in every resample (undecided, zero width);
    without per-episode ids the runs are resampled apart and the interval is wide."""
    a = one_stage_run({"bed": cell("bed", SUCCESS_14_OF_40)}, method="cnav")
    b = one_stage_run({"bed": cell("bed", SUCCESS_14_OF_40)}, method="replay")
    same = Bootstrap().difference([a], avg_statistic("sr"), [b])
    assert (same.value, same.ci, same.verdict()) == (0.0, [0.0, 0.0], UNDECIDED)
    a_old = one_stage_run({"bed": cell("bed", SUCCESS_14_OF_40, records=False)}, method="cnav")
    b_old = one_stage_run({"bed": cell("bed", SUCCESS_14_OF_40, records=False)}, method="replay")
    apart = Bootstrap().difference([a_old], avg_statistic("sr"), [b_old])
    assert apart.low < -10 and apart.high > 10 and apart.verdict() == UNDECIDED
    # one more success on a shared episode: every paired resample differs by 0 or 2.5 points, never less
    better = one_stage_run({"bed": cell("bed", [1] + SUCCESS_14_OF_40[1:14] + [1] + SUCCESS_14_OF_40[15:])})
    d = Bootstrap().difference([better], avg_statistic("sr"), [a])
    assert d.value == pytest.approx(2.5) and d.low >= 0.0


def test_seeds_are_resampled():
    """Two seeds, one all success and one all failure: the mean is 50 and, with no episode noise, the seed draw
    alone gives [0, 100] (a resample holds 0, 1 or 2 copies of the good seed)."""
    good = one_stage_run({"bed": cell("bed", [1] * 10)}, seed=0)
    bad = one_stage_run({"bed": cell("bed", [0] * 10)}, seed=1)
    both = Bootstrap().estimate([good, bad], last_statistic("sr"))
    assert both.value == 50.0 and both.ci == [0.0, 100.0]
    assert Bootstrap().estimate([bad, good], last_statistic("sr")) == both  # seed order does not matter


def test_continual_differences_use_the_seeds_both_methods_have():
    """A seed only one method has would add its own policy to the difference: A on seeds {0}, B on {0, 1} is
    compared on seed 0 alone (exactly 0 here, where both seed-0 runs are identical) and says so; sides with no
    seed in common are compared as they are; `Bootstrap.difference` itself takes the runs it is given."""
    from continual.quality_bars import paired_difference

    a0 = one_stage_run({"bed": cell("bed", SUCCESS_14_OF_40)}, method="cnav", seed=0)
    b0 = one_stage_run({"bed": cell("bed", SUCCESS_14_OF_40)}, method="replay", seed=0)
    b1 = one_stage_run({"bed": cell("bed", [1] * 40)}, method="replay", seed=1)
    d = paired_difference(Bootstrap(), [a0], avg_statistic("sr"), [b0, b1])
    assert (d.value, d.ci, d.seeds) == (0.0, [0.0, 0.0], (0,))
    assert shared_seeds([a0], [b0, b1]) == ([a0], [b0])
    apart = paired_difference(Bootstrap(), [a0], avg_statistic("sr"), [b1])
    assert apart.seeds == (0, 1) and apart.value == pytest.approx(35.0 - 100.0)
    every = Bootstrap().difference([a0], avg_statistic("sr"), [b0, b1])
    assert every.seeds == (0, 1) and every.value == pytest.approx(35.0 - (35.0 + 100.0) / 2)


def test_stage_positions_do_not_wrap():
    """-1 is the last stage; a position past the last stage is an error, not stage 1 again."""
    run = one_stage_run({"bed": cell("bed", SUCCESS_14_OF_40)})
    assert Bootstrap().point([run], stage_statistic(-1)) == Bootstrap().point([run], stage_statistic(0)) == 35.0
    with pytest.raises(IndexError, match="stage position 1 of a run with 1 stages"):
        Bootstrap().point([run], stage_statistic(1))


def test_verdicts_and_formatting():
    assert Estimate(3.0, 1.0, 5.0).verdict() == HOLDS
    assert Estimate(-3.0, -5.0, -1.0).verdict() == FAILS
    assert Estimate(1.0, -1.0, 3.0).verdict() == UNDECIDED and Estimate(0.0, 0.0, 0.0).verdict() == UNDECIDED
    assert Estimate(1.0).verdict() == NOT_MEASURED and Estimate(1.0).ci is None
    assert format_ci(37.5, [28.14, 46.9]) == "37.5 [28.1, 46.9]" and format_ci(None, None) == "-"
    assert format_pm(10.0, [2.0, 30.0]) == "10.0 ± 20.0" and format_pm(10.0, None) == "10.0"
    with pytest.raises(ValueError, match="unknown category set 'older'"):
        stage_statistic(0, "sr", "older")


def test_old_results_without_records_or_intervals_still_load(tmp_path):
    """A results.json from before per-episode records and intervals: it validates, SR intervals come from the
    counts, SPL ones are null, and the stage folder's evaluation.json fills the records in."""
    run = one_stage_run({"bed": cell("bed", SUCCESS_14_OF_40, records=False)})
    doc = run.to_json()
    doc.pop("intervals")
    for key in ("sr_ci95", "spl_ci95", "sr_new_ci95", "sr_old_ci95"):
        doc["stages"][0].pop(key)
    for part in ("avg", "last"):
        doc[part] = {"sr": doc[part]["sr"], "spl": doc[part]["spl"]}
    doc["stages"][0]["per_category"]["bed"] = {"sr": 35.0, "spl": 17.5, "episodes": 40}
    validate_results(doc)
    (tmp_path / "results.json").write_text(json.dumps(doc))
    loaded = load_results(tmp_path)
    assert loaded.avg.sr_ci95 is not None and loaded.avg.spl_ci95 is None
    records = cell("bed", SUCCESS_14_OF_40)["per_episode"]
    episodes = [{"episode_id": i, "category": "bed", "success": bool(s), "spl": v}
                for i, s, v in zip(records["episode_id"], records["success"], records["spl"], strict=True)]
    (tmp_path / "stage_1").mkdir()
    (tmp_path / "stage_1" / "evaluation.json").write_text(json.dumps({"episodes": episodes}))
    filled = load_results(tmp_path)
    assert filled.stages[0].per_category["bed"].per_episode.episode_id == records["episode_id"]
    assert filled.avg.spl_ci95 is not None
    assert attach_stage_episodes(filled, tmp_path) == 0  # nothing left to fill


def test_per_episode_records_are_validated(tmp_path):
    doc = one_stage_run({"bed": cell("bed", SUCCESS_14_OF_40)}).to_json()
    save_results(tmp_path, doc)  # valid as written
    for edit, message in (
            (lambda d: d["per_episode"]["success"].pop(), r"per_episode must hold 40 episodes"),
            (lambda d: d["per_episode"]["success"].__setitem__(0, 2), r"per_episode\.success must be a list of 0 / 1"),
            (lambda d: d["per_episode"]["success"].__setitem__(20, 1), r"per_category\.bed\.sr = 35\.0 disagrees"),
            (lambda d: d["per_episode"]["episode_id"].__setitem__(1, "bed-000"), r"must not repeat an episode"),
            (lambda d: d.update(sr_ci95=[60.0, 40.0]), r"per_category\.bed\.sr_ci95 must be \[low, high\] with"),
    ):
        bad = copy.deepcopy(doc)
        edit(bad["stages"][0]["per_category"]["bed"])
        with pytest.raises(ResultsError, match=message):
            validate_results(bad)
    bad = copy.deepcopy(doc)
    bad["avg"]["sr_ci95"] = "wide"
    with pytest.raises(ResultsError, match=r"^results: avg\.sr_ci95 must be \[low, high\] or null"):
        validate_results(bad)


def test_evaluation_keeps_per_episode_records_for_the_results():
    """`aggregate` (the evaluation's per-category results) carries the episodes into StageResult.from_eval."""
    from agents.evaluation.records import EpisodeRecord, aggregate

    def record(i: int, category: str, success: bool) -> EpisodeRecord:
        return EpisodeRecord(episode_id=f"e{i}", category=category, house_seed=1, success=success,
                             spl=0.8 if success else 0.0, soft_spl=0.5, steps=10, distance_to_goal=0.0,
                             geodesic_distance=2.0, path_length=2.5, called_stop=True)

    records = [record(0, "bed", True), record(1, "bed", False), record(2, "sofa", True)]
    per_category, sr, _, _ = aggregate(records, ["bed", "sofa"])
    assert per_category["bed"]["per_episode"] == {"episode_id": ["e0", "e1"], "success": [1, 0], "spl": [0.8, 0.0]}
    stage = StageResult.from_eval(1, ["bed", "sofa"], ["bed", "sofa"], per_category, 1.0)
    assert stage.sr == sr == 75.0 and stage.per_category["sofa"].per_episode.success == [True]
    assert stage.spl_ci95 is not None and stage.to_json()["per_category"]["bed"]["per_episode"]["spl"] == [0.8, 0.0]


def test_house_bootstrap_draws_houses_not_episodes():
    """`HouseBootstrap`: with every episode its own house it is the episode bootstrap (scipy's percentile
    interval, up to resampling noise); with two houses, one all successes and one all failures, a resample
    holds 0, 1 or 2 copies of each, so the interval spans [0, 100] where the episode bootstrap's is narrow;
    one house for all episodes leaves no spread; an episode of no known house gives no interval."""
    from continual.intervals import HouseBootstrap

    run = one_stage_run({"bed": cell("bed", SUCCESS_14_OF_40)})
    ids = [f"bed-{i:03d}" for i in range(40)]
    own = HouseBootstrap({i: n for n, i in enumerate(ids)}).estimate([run], avg_statistic("sr"))
    ref = stats.bootstrap((100.0 * np.array(SUCCESS_14_OF_40, dtype=float),), np.mean, n_resamples=20_000,
                          confidence_level=0.95, method="percentile", random_state=0).confidence_interval
    assert own.low == pytest.approx(ref.low, abs=2.6) and own.high == pytest.approx(ref.high, abs=2.6)

    halves = one_stage_run({"bed": cell("bed", [1] * 20 + [0] * 20)})
    two = {i: ("a" if n < 20 else "b") for n, i in enumerate(ids)}
    clustered = HouseBootstrap(two).estimate([halves], avg_statistic("sr"))
    episodes = Bootstrap().estimate([halves], avg_statistic("sr"))
    assert clustered.value == episodes.value == 50.0
    assert clustered.ci == [0.0, 100.0] and 30.0 < episodes.low < episodes.high < 70.0
    assert HouseBootstrap(dict.fromkeys(ids, 7)).estimate([halves], avg_statistic("sr")).ci == [50.0, 50.0]
    assert HouseBootstrap({ids[0]: 1}).estimate([halves], avg_statistic("sr")) == Estimate(50.0)


def test_house_bootstrap_pairs_methods_by_house_and_skips_empty_draws():
    """The same house draw serves every run: identical outcomes differ by exactly 0; a category present in one
    house only is NaN in the resamples that miss that house, which the percentiles skip (`skipped`)."""
    from continual.intervals import HouseBootstrap

    a = one_stage_run({"bed": cell("bed", SUCCESS_14_OF_40)}, method="cnav")
    b = one_stage_run({"bed": cell("bed", SUCCESS_14_OF_40)}, method="replay")
    houses = {f"bed-{i:03d}": i % 5 for i in range(40)}
    d = HouseBootstrap(houses).difference([a], avg_statistic("sr"), [b])
    assert d.value == 0.0 and d.ci == [0.0, 0.0]
    two = one_stage_run({"bed": cell("bed", SUCCESS_14_OF_40), "chair": cell("chair", [1, 0] * 5)})
    houses.update({f"chair-{i:03d}": 0 for i in range(10)})  # every chair episode in house 0
    boot = HouseBootstrap(houses)
    estimate = boot.estimate([two], avg_statistic("sr"))
    assert estimate.ci is not None and 0 < boot.skipped < boot.resamples  # P(no house 0 in 5 draws) = 0.33


def test_house_bootstrap_draws_once_for_all_categories():
    """bed succeeds only in house a, chair only in house b, 10 episodes each per house: a resample that draws
    a and b unequally moves bed and chair in opposite directions, so with one draw shared by both categories
    their mean stays exactly 50 in every resample (a draw per category would spread it)."""
    from continual.intervals import HouseBootstrap

    success = [1] * 10 + [0] * 10
    run = one_stage_run({"bed": cell("bed", success), "chair": cell("chair", success[::-1])})
    houses = {f"{c}-{i:03d}": ("a" if i < 10 else "b") for c in ("bed", "chair") for i in range(20)}
    estimate = HouseBootstrap(houses).estimate([run], avg_statistic("sr"))
    assert estimate.value == 50.0 and estimate.ci == [50.0, 50.0]

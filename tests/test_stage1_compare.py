"""Paired comparison of stage-1 settings (`continual.stage1_compare`, `scripts/compare_stage1.py`): known
cases, the McNemar test against scipy, and the refusals."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from scipy.stats import binomtest

from continual.stage1_compare import CompareError, compare_settings, format_comparison, read_record

ROOT = Path(__file__).resolve().parent.parent
CATEGORIES = ("bed", "chair", "plant")


def episodes(successes: set[int], n_per_category: int = 10) -> list[dict]:
    """Records of 3 x n episodes; episode i (counted over categories) succeeds when i is in `successes`."""
    rows = []
    for c, category in enumerate(CATEGORIES):
        for k in range(n_per_category):
            i = c * n_per_category + k
            rows.append({"episode_id": f"{category}-{k:02d}", "category": category, "success": i in successes,
                         "spl": 0.5 if i in successes else 0.0})
    return rows


def test_identical_settings_differ_by_exactly_nothing():
    rows = episodes(set(range(0, 30, 2)))
    c = compare_settings([("A", 0, rows)], [("B", 0, rows)])
    assert c["difference"] == {"value": 0.0, "ci95": [0.0, 0.0], "verdict": "undecided"}
    assert c["a"]["sr"] == c["b"]["sr"] == 50.0
    assert c["pairs"] == {"both": 15, "only_a": 0, "only_b": 0, "neither": 15, "mcnemar_p": 1.0}


def test_a_setting_that_always_wins_holds_and_the_reverse_fails():
    every, none = episodes(set(range(30))), episodes(set())
    win = compare_settings([("A", 0, every)], [("B", 0, none)])
    assert win["difference"] == {"value": 100.0, "ci95": [100.0, 100.0], "verdict": "holds"}
    assert win["pairs"]["only_a"] == 30 and win["pairs"]["mcnemar_p"] == round(binomtest(30, 30).pvalue, 4)
    assert compare_settings([("A", 0, none)], [("B", 0, every)])["difference"]["verdict"] == "fails"


def test_mcnemar_counts_the_discordant_episodes_as_scipy_does():
    a = episodes(set(range(12)))  # 0..11
    b = episodes({0, 1, 2, 3, 20})  # both: 0..3; only A: 4..11 (8); only B: 20 (1)
    c = compare_settings([("A", 0, a)], [("B", 0, b)])
    assert {k: c["pairs"][k] for k in ("both", "only_a", "only_b", "neither")} == {
        "both": 4, "only_a": 8, "only_b": 1, "neither": 17}
    assert c["pairs"]["mcnemar_p"] == round(binomtest(8, 9).pvalue, 4)
    assert c["difference"]["value"] == pytest.approx(100 * 12 / 30 - 100 * 5 / 30, abs=0.01)
    low, high = c["difference"]["ci95"]
    assert 0 < low < c["difference"]["value"] < high  # 8 against 1: the paired interval clears 0
    assert "only A 8, only B 1" in format_comparison(c)


def test_a_setting_of_two_seeds_is_their_mean_and_has_no_episode_pairs():
    a = [("A0", 0, episodes(set(range(18)))), ("A1", 1, episodes(set(range(12))))]  # 60 and 40
    c = compare_settings(a, [("B", 0, episodes(set(range(15))))])
    assert c["a"]["sr"] == 50.0 and c["a"]["seeds"] == [0, 1] and "pairs" not in c
    assert c["difference"]["value"] == 0.0 and c["difference"]["verdict"] == "undecided"


def test_decoding_draws_of_a_seed_are_averaged_per_episode_before_seeds_are_drawn():
    """Two draws of seed 0 (12 and 18 of 30) and two of seed 1 (6 and 12): SR is the mean of all four (40),
    one seed's two draws are one record of their per-episode mean (episodes 0-11 always, 12-17 half: 50), and a
    repeated (seed, draw) pair is refused."""
    a = [("A0d0", 0, episodes(set(range(12))), 0), ("A0d1", 0, episodes(set(range(18))), 1),
         ("A1d0", 1, episodes(set(range(6))), 0), ("A1d1", 1, episodes(set(range(12))), 1)]
    b = [("B0", 0, episodes(set(range(15)))), ("B1", 1, episodes(set(range(15))))]
    c = compare_settings(a, b)
    assert c["a"]["sr"] == 40.0 and c["a"]["seeds"] == [0, 1]
    assert c["a"]["decoding_seeds"] == {"0": [0, 1], "1": [0, 1]}
    assert c["difference"]["value"] == -10.0
    low, high = c["a"]["sr_ci95"]
    assert low < 40.0 < high
    merged = compare_settings(a[:2], [("B0", 0, episodes(set(range(15))))])
    assert merged["a"]["sr"] == 50.0 and "pairs" not in merged
    assert "4 decoding draws" in format_comparison(c)
    with pytest.raises(CompareError, match="repeats a \\(training seed, decoding seed\\) pair"):
        compare_settings([*a, ("again", 1, episodes(set()), 1)], b)


def test_refuses_other_episodes_and_repeated_seeds():
    rows = episodes({1})
    with pytest.raises(CompareError, match="other episodes than A"):
        compare_settings([("A", 0, rows)], [("B", 0, episodes({1}, n_per_category=9))])
    with pytest.raises(CompareError, match="repeats a \\(training seed, decoding seed\\) pair"):
        compare_settings([("A0", 0, rows), ("A1", 0, rows)], [("B", 0, rows)])
    with pytest.raises(CompareError, match="at least one record"):
        compare_settings([], [("B", 0, rows)])


def test_cli_reads_committed_records_and_refuses_a_folder_that_is_not_one(tmp_path):
    for name, seed, wins in (("a_s0", 0, set(range(20))), ("b_s0", 0, set(range(10)))):
        folder = tmp_path / name
        folder.mkdir()
        (folder / "summary.json").write_text(json.dumps({"seed": seed, **({"decoding_seed": 3} if name == "b_s0"
                                                                            else {})}))
        (folder / "episodes.json").write_text(json.dumps(episodes(wins)))
    assert read_record(tmp_path / "a_s0")[:2] == ("a_s0", 0)
    assert read_record(tmp_path / "a_s0")[3] == 0 and read_record(tmp_path / "b_s0")[3] == 3  # 0 where none
    out = subprocess.run([sys.executable, "scripts/compare_stage1.py", "--a", str(tmp_path / "a_s0"), "--b",
                          str(tmp_path / "b_s0"), "--json"], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["difference"]["value"] == pytest.approx(100 / 3, abs=0.01)
    bad = subprocess.run([sys.executable, "scripts/compare_stage1.py", "--a", str(tmp_path), "--b",
                          str(tmp_path / "b_s0")], cwd=ROOT, capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.strip() == f"error: {tmp_path} is not a stage-1 record (summary.json " \
                                                         "and episodes.json expected)"


def test_module_examples_run():
    import doctest

    import continual.stage1_compare as module

    result = doctest.testmod(module)
    assert result.attempted > 0 and result.failed == 0

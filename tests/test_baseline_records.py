"""Per-stage records of agents that learn nothing per stage (continual/baseline_records.py) and README's table."""

from __future__ import annotations

from pathlib import Path

import pytest
from scipy.stats import binomtest

from cnav_sapien.splits import seen_categories
from continual.baseline_records import (
    BaselineRecordError,
    baseline_summary,
    format_baselines_table,
    read_baseline_records,
    readme_baselines_table,
    stage_rows,
)

ROOT = Path(__file__).resolve().parents[1]


def evaluation(successes: dict[str, int], per_category: int = 4) -> dict:
    episodes = []
    for cat, wins in successes.items():
        for k in range(per_category):
            episodes.append({"episode_id": f"{cat}-{k}", "category": cat, "house_seed": 1, "success": k < wins,
                             "spl": 0.5 if k < wins else 0.0, "soft_spl": 0.5, "steps": 10,
                             "distance_to_goal": 0.5 if k < wins else 3.0, "geodesic_distance": 4.0,
                             "path_length": 5.0, "called_stop": True, "stop_prob": 0.5})
    return {"policy": "frontier", "split": "hm3d", "preset": "small", "house_range": "eval", "max_steps": 500,
            "seed": 0, "episodes": episodes, "seconds": 10.0, "steps": 10 * len(episodes), "workers": 1}


def test_each_stage_averages_the_categories_seen_so_far():
    wins = {"bed": 4, "chair": 2, "plant": 0, "toilet": 1, "tv_monitor": 3, "sofa": 2}
    rows = stage_rows(evaluation(wins))
    assert [r["stage"] for r in rows] == [1, 2, 3, 4]
    for r in rows:
        cats = list(seen_categories("hm3d", r["stage"]))
        assert r["categories"] == cats and r["episodes"] == 4 * len(cats)
        assert r["sr"] == pytest.approx(100 * sum(wins[c] for c in cats) / (4 * len(cats)), abs=0.01)
        ci = binomtest(sum(wins[c] for c in cats), 4 * len(cats)).proportion_ci(method="wilson")
        assert r["sr_ci95"] == pytest.approx([100 * ci.low, 100 * ci.high], abs=0.051)  # rounded to 0.1
        assert r["outcomes"]["success"] == sum(wins[c] for c in cats)
    assert rows[0]["spl"] == pytest.approx(100 * (4 + 2) * 0.5 / 12, abs=0.01)


def test_stages_stop_where_a_category_is_missing_and_stage_1_is_required():
    assert [r["stage"] for r in stage_rows(evaluation({"bed": 1, "chair": 1, "plant": 1, "toilet": 0}))] == [1, 2]
    with pytest.raises(BaselineRecordError, match="--stages 1 2 3 4"):
        stage_rows(evaluation({"bed": 1, "chair": 1}))


def test_table_row_and_speed():
    summary = baseline_summary(evaluation({"bed": 4, "chair": 2, "plant": 0}), name="frontier", setting="s")
    assert summary["steps_per_s"] == pytest.approx(12.0) and len(summary["stages"]) == 1
    row = format_baselines_table([{**summary, "record": "frontier_small"}]).splitlines()[-1]
    assert "| frontier | s | eval | 12 → 12 | 50.0 (" in row and "| - | - | - |" in row and "6 / 6 / 0" in row


def test_readme_table_is_the_one_the_committed_records_give():
    records = read_baseline_records(ROOT / "benchmarks" / "baselines")
    assert readme_baselines_table((ROOT / "README.md").read_text()) == format_baselines_table(records), (
        "README's baselines table is stale: python scripts/record_baseline.py --write-readme")


def test_zero_shot_rows_for_the_continual_table():
    """The agents that learn nothing per stage stand as rows under the methods of the continual results table:
    SR after each stage, Avg (the mean of the four) and Last; a record of another preset gives none."""
    from continual.baseline_records import zero_shot_summaries
    from continual.benchmark_table import results_markdown

    wins = {"bed": 4, "chair": 2, "plant": 0, "toilet": 1, "tv_monitor": 3, "sofa": 2}
    summary = {**baseline_summary(evaluation(wins), name="frontier", setting="s"), "record": "frontier_small"}
    rows = zero_shot_summaries([summary], split="hm3d", preset="small")
    srs = [r["sr"] for r in summary["stages"]]
    assert rows == [{"name": "frontier", "record": "frontier_small", "stage_sr": srs, "avg_sr": sum(srs) / 4,
                     "last_sr": srs[-1]}]
    assert zero_shot_summaries([summary], split="hm3d", preset="tiny") == []  # another preset: no row
    method = {"method": "finetune", "label": "Finetuning", "arch": "bev", "split": "hm3d", "preset": "small",
              "seeds": [0], "wall_min": None, "stages": [{"sr": None, "sr_old": None}] * 4,
              "avg": {"sr": None, "spl": None}, "last": {"sr": None, "spl": None}}
    table = results_markdown([method], rows).splitlines()
    stage_cells = " / ".join(f"{sr:.1f}" for sr in srs)
    assert table[-1] == (f"| frontier, learns nothing (`benchmarks/baselines/frontier_small`) | - | {stage_cells} "
                         f"| - | {sum(srs) / 4:.1f} | - | {srs[-1]:.1f} | - | - |")

"""Stage-1 records: the Wilson interval (checked against its closed form), outcomes, the written files."""

from __future__ import annotations

import json
import math

import pytest

from continual.intervals import wilson_interval
from continual.stage1_records import (
    REQUIRED,
    evaluation_and_training,
    outcomes,
    read_stage1_records,
    stage1_summary,
    write_stage1_record,
)


def _closed_form_wilson(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return 100 * (centre - half), 100 * (centre + half)


@pytest.mark.parametrize(("k", "n"), [(0, 75), (23, 75), (38, 75), (75, 75), (1, 3)])
def test_wilson_matches_the_closed_form(k, n):
    low, high = wilson_interval(k, n)
    ref = _closed_form_wilson(k, n)
    assert low == pytest.approx(ref[0], abs=0.06) and high == pytest.approx(ref[1], abs=0.06)
    assert low <= 100 * k / n <= high


def test_wilson_known_case_and_bad_input():
    assert wilson_interval(23, 75) == [21.4, 41.8]   # 30.7 % of 75 episodes
    with pytest.raises(ValueError, match="at least one episode"):
        wilson_interval(0, 0)


def _evaluation():
    eps = [{"episode_id": f"e{i}", "category": "bed" if i % 2 else "chair", "house_seed": 1, "success": i < 3,
            "spl": 0.5 if i < 3 else 0.0, "soft_spl": 0.4, "steps": 10, "distance_to_goal": 0.0 if i < 3 else 2.0,
            "called_stop": i < 5, "geodesic_distance": 3.0, "path_length": 4.0} for i in range(8)]
    return {"split": "hm3d", "preset": "tiny", "stages": [1], "episodes": eps, "sr": 37.5, "spl": 18.75,
            "soft_spl": 40.0, "per_category": {"bed": {"sr": 50.0, "spl": 25.0, "episodes": 4},
                                               "chair": {"sr": 25.0, "spl": 12.5, "episodes": 4}},
            "seconds": 3.0, "steps": 80}


def test_outcomes_and_summary_and_files(tmp_path):
    ev = _evaluation()
    assert outcomes(ev["episodes"]) == {"success": 3, "false_stop": 2, "timeout": 3}
    train = {"train_steps": 40, "train_seconds": 5.0, "train_final": {"bc_loss": 0.5}, "train_frames": 100,
             "trajectories": 8, "policy_overrides": {}}
    summary = stage1_summary(ev, arch="bev", setting="test", seed=0, house_range="eval", train=train)
    assert all(k in summary for k in REQUIRED)
    assert summary["episodes"] == 8 and summary["sr_ci95"] == wilson_interval(3, 8)
    assert summary["train"]["final_bc_loss"] == 0.5
    assert summary["decoding_seed"] == 0 and stage1_summary({**ev, "seed": 2}, arch="bev", setting="test", seed=0,
                                                            house_range="eval")["decoding_seed"] == 2
    write_stage1_record(tmp_path / "r1", summary, ev, "python x.py")
    assert (tmp_path / "r1" / "command.txt").read_text() == "python x.py\n"
    assert len(json.loads((tmp_path / "r1" / "episodes.json").read_text())) == 8
    [read] = read_stage1_records(tmp_path)
    assert read["record"] == "r1" and read["sr"] == 37.5
    with pytest.raises(ValueError, match="house range must be one of"):
        stage1_summary(ev, arch="bev", setting="test", seed=0, house_range="evel", train=train)
    with pytest.raises(ValueError, match="played in 'val' houses, not 'eval'"):
        stage1_summary({**ev, "house_range": "val"}, arch="bev", setting="test", seed=0, house_range="eval")
    with pytest.raises(ValueError, match="lacks sr_ci95"):
        write_stage1_record(tmp_path / "r2", {k: 0 for k in REQUIRED if k != "sr_ci95"}, ev, "x")


def test_a_record_carries_its_checkpoint_and_refuses_a_large_or_missing_one(tmp_path, monkeypatch):
    import continual.stage1_records as records

    ev = _evaluation()
    summary = stage1_summary(ev, arch="bev", setting="test", seed=0, house_range="eval")
    ckpt = tmp_path / "policy_in_runs.pt"
    ckpt.write_bytes(b"\x01" * 100)
    out = write_stage1_record(tmp_path / "with_ckpt", summary, ev, "python x.py", checkpoint=ckpt)
    assert (out / "policy.pt").read_bytes() == ckpt.read_bytes()
    with pytest.raises(ValueError, match="is not a file"):
        write_stage1_record(tmp_path / "missing", summary, ev, "x", checkpoint=tmp_path / "nope.pt")
    monkeypatch.setattr(records, "MAX_CHECKPOINT_BYTES", 100)
    with pytest.raises(ValueError, match="has 100 bytes"):
        write_stage1_record(tmp_path / "large", summary, ev, "x", checkpoint=ckpt)
    assert not (tmp_path / "missing").exists() and not (tmp_path / "large").exists()  # nothing half written


def test_the_evaluation_and_training_of_each_kind_of_file():
    ev = _evaluation()
    train = {"train_steps": 40, "train_final": {"bc_loss": 0.5}}
    assert evaluation_and_training(ev) == (ev, None)  # evaluate_policy.py --out, no training facts
    assert evaluation_and_training(ev, train) == (ev, train)
    single = {"arch": "bev", "results": {"bev": ev}, **train}  # train_policy.py's summary.json
    assert evaluation_and_training(single) == (ev, single)
    dagger_round = {"round": 2, "evaluation": ev, "train_trajectories": 9, **train}  # round_<r>/result.json
    got_ev, got_train = evaluation_and_training(dagger_round)
    assert got_ev is ev and got_train is dagger_round
    summary = stage1_summary(got_ev, arch="bev", setting="x", seed=0, house_range="val", train=got_train)
    assert summary["train"]["trajectories"] == 9 and summary["train"]["final_bc_loss"] == 0.5
    # a committed record's summary.json gives the training facts of a re-evaluated committed checkpoint
    _, from_record = evaluation_and_training(ev, summary)
    again = stage1_summary(ev, arch="bev", setting="y", seed=0, house_range="eval", train=from_record)
    assert again["train"] == summary["train"]


def test_readme_stage1_table_is_the_generated_one():
    """README quotes the committed records of eval houses, the records folder's README.md all of them: both
    must be what scripts/stage1_table.py generates."""
    from pathlib import Path

    from continual.stage1_records import (
        README_HOUSE_RANGES,
        RECORDS_INDEX,
        format_stage1_table,
        readme_stage1_table,
        records_index,
    )

    root = Path(__file__).resolve().parent.parent
    records = read_stage1_records(root / "benchmarks" / "stage1")
    readme_table = readme_stage1_table((root / "README.md").read_text())
    assert readme_table == format_stage1_table(records, README_HOUSE_RANGES), (
        "README's stage-1 table is stale: python scripts/stage1_table.py --write")
    assert "| val |" not in readme_table and "| eval |" in readme_table
    assert (root / "benchmarks" / "stage1" / RECORDS_INDEX).read_text() == records_index(records), (
        "benchmarks/stage1/README.md is stale: python scripts/stage1_table.py --write")
    assert records_index(records).count("\n| ") == len(records) + 1  # header + one row per record
    draws = root / "benchmarks" / "stage1_draws"  # decoding draws of committed policies: indexed, not in README
    if draws.is_dir():
        assert (draws / RECORDS_INDEX).read_text() == records_index(read_stage1_records(draws)), (
            "benchmarks/stage1_draws/README.md is stale: python scripts/stage1_table.py --records "
            "benchmarks/stage1_draws --readme None --write")

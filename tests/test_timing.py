"""Where a run's time went (`continual.timing`): per-stage records summed, worker-seconds turned into wall."""

from __future__ import annotations

from types import SimpleNamespace

from continual.timing import EVAL_PHASES, format_breakdown, run_breakdown, stage_timing


def _stage(data: float, train: float, evaluation: float, workers: int, phases: dict) -> dict:
    result = SimpleNamespace(seconds=evaluation, workers=workers, timing_s=phases)
    return stage_timing(data, train, result)


def test_the_phases_are_the_rollouts():
    from agents.evaluation.rollout import TIMING_PHASES

    assert EVAL_PHASES == (*TIMING_PHASES, "other")


def test_breakdown_sums_stages_and_turns_worker_seconds_into_wall_seconds():
    two_workers = {"reset": 20.0, "encode": 40.0, "bev_map": 0.0, "policy": 10.0, "env_step": 100.0,
                   "pictures": 0.0, "other": 10.0, "total": 180.0, "steps": 600.0}
    one_worker = {"reset": 5.0, "encode": 10.0, "bev_map": 0.0, "policy": 2.0, "env_step": 20.0, "pictures": 0.0,
                  "other": 3.0, "total": 40.0, "steps": 150.0}
    stages = [_stage(300.0, 100.0, 100.0, 2, two_workers), _stage(0.5, 50.0, 45.0, 1, one_worker)]
    out = run_breakdown(stages)
    assert out["phases_s"] == {"data": 300.5, "train": 150.0, "eval": 145.0} and out["wall_s"] == 595.5
    # stage 1: 180 worker-seconds on 2 workers = 90 s of its 100 s wall; stage 2: 40 of 45
    assert out["eval_s"]["env_step"] == 100 / 2 + 20 and out["eval_s"]["encode"] == 40 / 2 + 10
    assert out["eval_s"]["startup_and_wait"] == (100 - 90) + (45 - 40)
    assert sum(out["eval_s"].values()) == out["phases_s"]["eval"]  # the parts cover the evaluation's wall time
    assert out["eval_steps"] == 750 and out["eval_steps_per_s"] == round(750 / 145, 2)
    lines = format_breakdown(out)
    assert lines[0].startswith("Wall time 596 s (9.9 min)")
    assert "| evaluation | 145 s | 24 % |" in lines
    assert "| env steps (simulation, render, expert) | 70 s | 48 % |" in lines


def test_a_run_without_records_has_no_breakdown():
    assert run_breakdown([]) is None
    assert run_breakdown([_stage(1.0, 1.0, 1.0, 1, {}), None]) is None  # a stage written before the records
    assert run_breakdown([{"train_s": 3.0}]) is None

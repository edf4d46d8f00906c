"""Where a continual run's time went, stage by stage.

Why: a `small` run must get from 1 h 40 min to 45 min (issue 21), and only a measured breakdown says which
part to make faster. Each stage records (`stage_timing`, in its `result.json` as `timing_s`):

- `data_s`: its demonstrations collected and encoded (or, when cached, only loaded);
- `train_s`: training with the strategy's hooks (buffers, teachers, merges);
- `eval_s`: the closed-loop evaluation's wall time, and `eval_phases_s`: where its workers spent it
  (`agents.evaluation.rollout.TIMING_PHASES`: env resets with house rebuilds, the frozen encoder, the bev map,
  the policy, env steps = simulation + render + expert, pictures; `other`: Python between them), in
  worker-seconds, with `eval_workers`.

`run_breakdown` sums the stages and turns the evaluation's worker-seconds into wall seconds (divided by the
workers); what is left of the evaluation's wall time is `startup_and_wait` (spawning workers, imports, the
first picture of each process, waiting for the slowest worker). A first stage adopted from another run
(`--first-stage-from`) keeps the times its source spent on it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from agents.evaluation.rollout import TIMING_PHASES

STAGE_PHASES = ("data", "train", "eval")
EVAL_PHASES = (*TIMING_PHASES, "other")
"""the parts of an evaluation: the rollout's phases and "other" (Python between them)"""


def stage_timing(data_seconds: float, train_seconds: float, evaluation) -> dict[str, Any]:
    """One stage's `timing_s` record from its measured data and training seconds and its `EvalResult`."""
    return {"data_s": round(float(data_seconds), 2), "train_s": round(float(train_seconds), 2),
            "eval_s": round(float(evaluation.seconds), 2), "eval_workers": int(evaluation.workers),
            "eval_phases_s": dict(evaluation.timing_s)}


def adopted_stage_timing(data_seconds: float) -> dict[str, Any]:
    """`timing_s` of a stage taken from another run (`--first-stage-from`): what this run spent on it, its
    demonstrations (loaded, or collected and encoded here) and no training or evaluation (the source's record
    keeps those), so a run's breakdown adds up to its own wall time."""
    return {"data_s": round(float(data_seconds), 2), "train_s": 0.0, "eval_s": 0.0, "eval_workers": 1,
            "eval_phases_s": {}}


def run_breakdown(stages: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
    """Wall seconds per phase over a run's stages (their `timing_s` records, e.g. `StageResult.extra`), or None
    when a stage has none (a run written before they were recorded)."""
    if not stages or any(not isinstance(s, Mapping) or "eval_s" not in s for s in stages):
        return None
    phases = {p: sum(float(s[f"{p}_s"]) for s in stages) for p in STAGE_PHASES}
    evaluation = dict.fromkeys((*EVAL_PHASES, "startup_and_wait"), 0.0)
    steps = 0.0
    for s in stages:
        workers = max(1, int(s.get("eval_workers", 1)))
        worker = s.get("eval_phases_s") or {}
        for p in EVAL_PHASES:
            evaluation[p] += float(worker.get(p, 0.0)) / workers
        evaluation["startup_and_wait"] += max(0.0, float(s["eval_s"]) - float(worker.get("total", 0.0)) / workers)
        steps += float(worker.get("steps", 0.0))
    wall = sum(phases.values())
    return {"wall_s": round(wall, 1), "phases_s": {k: round(v, 1) for k, v in phases.items()},
            "eval_s": {k: round(v, 1) for k, v in evaluation.items()}, "eval_steps": int(steps),
            "eval_steps_per_s": round(steps / phases["eval"], 2) if phases["eval"] > 0 else None}


def format_breakdown(breakdown: Mapping[str, Any]) -> list[str]:
    """Markdown lines: the run's wall time by phase, then the evaluation's by part (seconds and share)."""
    wall = breakdown["wall_s"]

    def row(name: str, seconds: float, of: float) -> str:
        share = f"{100 * seconds / of:.0f} %" if of > 0 else "-"
        return f"| {name} | {seconds:,.0f} s | {share} |"

    names = {"data": "demonstrations (collect + encode, or load)", "train": "training (with the strategy's hooks)",
             "eval": "evaluation"}
    lines = [f"Wall time {wall:,.0f} s ({wall / 60:.1f} min) over the stages:", "", "| phase | time | share |",
             "|---|---|---|", *[row(names[p], breakdown["phases_s"][p], wall) for p in STAGE_PHASES]]
    eval_wall = breakdown["phases_s"]["eval"]
    parts = {"reset": "env resets (house rebuilds)", "encode": "frozen encoder", "bev_map": "bev map",
             "policy": "policy", "env_step": "env steps (simulation, render, expert)", "pictures": "pictures",
             "other": "Python between them", "startup_and_wait": "worker start-up and waiting"}
    rate = breakdown["eval_steps_per_s"]
    lines += ["", f"Evaluation, {breakdown['eval_steps']:,} steps"
              + (f" ({rate:.1f} steps/s)" if rate is not None else "") + ", by part (wall seconds: worker-seconds "
              "divided by the workers):", "", "| part | time | share |", "|---|---|---|",
              *[row(parts[p], breakdown["eval_s"][p], eval_wall) for p in parts]]
    return lines


def breakdown_of(run) -> dict[str, Any] | None:
    """`run_breakdown` over a `continual.results.RunResults`' stages' `timing_s` (None: not recorded)."""
    return run_breakdown([stage.extra.get("timing_s") for stage in run.stages])


def timing_row(name: str, run) -> str | None:
    """One markdown row (`TIMING_HEADER`) of where a `RunResults`' time went (`breakdown_of`): wall time, its
    phases, the evaluation's steps and rate and its largest parts; None when the run did not record it. README's
    block (`continual.benchmark_table`) and the benchmark folder's index (`continual.benchmark_commit`) show it."""
    b = breakdown_of(run)
    if b is None:
        return None
    ev, eval_wall = b["eval_s"], b["phases_s"]["eval"]
    parts = {"env steps": ev["env_step"], "encoder": ev["encode"], "policy": ev["policy"],
             "resets": ev["reset"], "start-up and waiting": ev["startup_and_wait"]}
    shares = ", ".join(f"{k} {100 * v / eval_wall:.0f} %" for k, v in parts.items()) if eval_wall > 0 else "-"
    rate = "-" if b["eval_steps_per_s"] is None else f"{b['eval_steps_per_s']:.1f}"
    return (f"| `{name}` | {b['wall_s'] / 60:.1f} min | {b['phases_s']['data'] / 60:.1f} min "
            f"| {b['phases_s']['train'] / 60:.1f} min | {eval_wall / 60:.1f} min | {b['eval_steps']:,} "
            f"({rate} steps/s) | {shares} |")


TIMING_HEADER = ("| run | wall time | demonstrations | training | evaluation | eval steps (steps/s) "
                 "| evaluation by part |", "|---|---|---|---|---|---|---|")

"""Agents that learn nothing per stage (the frontier agent, the forward / random baselines) as committed
records with per-stage numbers: `benchmarks/baselines/<name>/summary.json`, `episodes.json`, `command.txt`.

Why per stage from one evaluation: such an agent is the same after every stage, so its SR after stage k on
"all categories seen so far" is the mean over those categories of its per-category SR on the same episodes
the continual runs play; evaluating all four stages' categories once (`evaluate_policy.py --stages 1 2 3 4`)
gives every stage's row without playing an episode twice. SR is the mean of per-category SR (the paper's
average); with the benchmark's equal episode counts it equals the pooled success rate, whose 95 % Wilson
interval is given.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from cnav_sapien.splits import NUM_STAGES, seen_categories

from .intervals import wilson_interval
from .stage1_records import outcomes, read_records, write_record
from .tables import generated_block, replace_generated_block

TABLE_BLOCK = "baselines-table"
"""README's markers: <!-- baselines-table:start --> ... <!-- baselines-table:end -->"""


class BaselineRecordError(ValueError):
    """An evaluation that cannot make a per-stage record (one line)."""


def stage_rows(evaluation: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Per stage k = 1..4: the categories seen by k, episodes, SR / SPL (mean over those categories), the SR's
    95 % Wilson interval and the outcomes; only stages whose categories were all evaluated."""
    split = evaluation["split"]
    episodes = evaluation["episodes"]
    by_category: dict[str, list[Mapping[str, Any]]] = {}
    for e in episodes:
        by_category.setdefault(e["category"], []).append(e)
    rows = []
    for stage in range(1, NUM_STAGES + 1):
        cats = list(seen_categories(split, stage))
        if any(c not in by_category for c in cats):
            break
        eps = [e for c in cats for e in by_category[c]]
        sr = sum(100.0 * sum(bool(e["success"]) for e in by_category[c]) / len(by_category[c]) for c in cats)
        spl = sum(100.0 * sum(float(e["spl"]) for e in by_category[c]) / len(by_category[c]) for c in cats)
        rows.append({"stage": stage, "categories": cats, "episodes": len(eps), "sr": round(sr / len(cats), 2),
                     "spl": round(spl / len(cats), 2),
                     "sr_ci95": wilson_interval(sum(bool(e["success"]) for e in eps), len(eps)),
                     "outcomes": outcomes(eps)})
    if not rows:
        raise BaselineRecordError(f"the evaluation holds no episodes of every stage-1 category of {split} "
                                  f"({', '.join(seen_categories(split, 1))}); evaluate with --stages 1 2 3 4")
    return rows


def baseline_summary(evaluation: Mapping[str, Any], *, name: str, setting: str) -> dict[str, Any]:
    """The record of one `EvalResult.to_json()`: per-stage rows, the policy's label, speed."""
    return {"name": name, "setting": setting, "policy": evaluation["policy"], "split": evaluation["split"],
            "preset": evaluation["preset"], "house_range": evaluation.get("house_range", "eval"),
            "max_steps": evaluation["max_steps"], "seed": evaluation["seed"], "stages": stage_rows(evaluation),
            "eval_seconds": round(float(evaluation["seconds"]), 1), "eval_steps": int(evaluation["steps"]),
            "steps_per_s": round(float(evaluation["steps"]) / max(float(evaluation["seconds"]), 1e-9), 2),
            "workers": evaluation.get("workers")}


def write_baseline_record(out_dir: str | Path, summary: Mapping[str, Any], evaluation: Mapping[str, Any],
                          command: str) -> Path:
    """Write `summary.json`, `episodes.json` (per-episode results) and `command.txt`."""
    return write_record(out_dir, summary, evaluation, command)


def read_baseline_records(root: str | Path) -> list[dict[str, Any]]:
    """Every record under `root` (sorted by folder), each with its folder as `record`."""
    return read_records(root)


def format_baselines_table(records: Sequence[Mapping[str, Any]]) -> str:
    """README's table: one row per record, SR (95 % CI) after each stage, stage-1 outcomes, steps/s."""
    header = ("| agent | setting | houses | episodes (stage 1 → 4) | SR after stage 1 | 2 | 3 | 4 | SPL stage 1 / 4 "
              "| stage 1: success / false stop / time-out | steps/s | record |\n"
              "|---|---|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for r in records:
        stages = {s["stage"]: s for s in r["stages"]}
        cells = []
        for k in range(1, NUM_STAGES + 1):
            s = stages.get(k)
            cells.append("-" if s is None else f"{s['sr']:.1f} ({s['sr_ci95'][0]:.1f}–{s['sr_ci95'][1]:.1f})")
        first, last = stages[1], stages[max(stages)]
        o = first["outcomes"]
        rows.append(f"| {r['name']} | {r['setting']} | {r['house_range']} | {first['episodes']} → {last['episodes']} "
                    f"| {' | '.join(cells)} | {first['spl']:.1f} / {last['spl']:.1f} | "
                    f"{o['success']} / {o['false_stop']} / {o['timeout']} | {r['steps_per_s']:.1f} | "
                    f"`{r['record']}` |")
    return "\n".join([header, *rows])


def readme_baselines_table(readme: str) -> str:
    return generated_block(readme, TABLE_BLOCK)


def replace_readme_baselines_table(readme: str, table: str) -> str:
    return replace_generated_block(readme, TABLE_BLOCK, table)


def zero_shot_summaries(records: Sequence[Mapping[str, Any]], *, split: str, preset: str) -> list[dict[str, Any]]:
    """What the continual results table shows of these agents (records of `split` / `preset` on eval houses, four
    stages): per agent its name, record, SR after each stage, Avg SR (the mean of the four stage SRs, the paper's
    Avg) and Last SR (after stage 4). `continual.benchmark_table` formats them as rows beside the methods."""
    return [{"name": r["name"], "record": r["record"], "stage_sr": [s["sr"] for s in r["stages"]],
             "avg_sr": sum(s["sr"] for s in r["stages"]) / NUM_STAGES, "last_sr": r["stages"][-1]["sr"]}
            for r in records
            if (r["split"], r["preset"], r.get("house_range", "eval")) == (split, preset, "eval")
            and len(r["stages"]) == NUM_STAGES]

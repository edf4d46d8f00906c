"""Stage-1 measurements as small committed records: `benchmarks/stage1/<name>/summary.json`, `episodes.json`,
`command.txt`.

Why: `data/` and `runs/` vanish with the machine, and a stage-1 SR is only worth quoting with its sample size
and interval. A record holds what README quotes (arch, setting, seed, split, preset, house range, episodes, SR,
SPL, a 95 % Wilson interval on SR, the outcomes, the final BC loss) and the per-episode results it came from,
so the numbers can be recomputed and compared without re-running anything.

The interval: SR here is the mean over categories of per-category SR; with the same number of episodes per
category (the benchmark's design) that equals the pooled success rate, whose Wilson interval
(`scipy.stats.binomtest(...).proportion_ci(method="wilson")`) is given. With unequal counts `sr_pooled` says so.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from continual.intervals import wilson_interval
from continual.tables import generated_block, replace_generated_block

EPISODE_KEYS = ("episode_id", "category", "house_seed", "success", "spl", "soft_spl", "steps", "distance_to_goal",
                "called_stop", "stop_prob", "goal_visible", "goal_distance")
REQUIRED = ("arch", "setting", "seed", "split", "preset", "house_range", "episodes", "sr", "spl", "sr_ci95")
MAX_CHECKPOINT_BYTES = 20_000_000
"""a record carries its policy checkpoint only under this size (the repository stays cloneable; issue 20 asks
for the best stage-1 checkpoint "when it is under 20 MB")"""
CHECKPOINT_NAME = "policy.pt"


def outcomes(episodes: Sequence[Mapping[str, Any]]) -> dict[str, int]:
    """successes, false stops (stop called away from the goal), time-outs (never stopped) of JSON episode
    records, as `agents.evaluation.records.outcome_counts` counts them."""
    from agents.evaluation.records import EpisodeRecord, outcome_counts

    counts = outcome_counts([EpisodeRecord(**e) for e in episodes])
    return {k: counts[k] for k in ("success", "false_stop", "timeout")}


def evaluation_and_training(data: Mapping[str, Any], train: Mapping[str, Any] | None = None
                            ) -> tuple[Mapping[str, Any], Mapping[str, Any] | None]:
    """The evaluation and the training facts in a file `scripts/record_stage1.py` is given: an
    `evaluate_policy.py --out` (training facts from `train`, when given), a `train_policy.py` summary.json (its
    policy's result and its own training facts) or a DAgger round's `round_<r>/result.json` (the round's
    evaluation and training)."""
    if "results" in data:
        return data["results"][data["arch"]], train if train is not None else data
    if "round" in data and "evaluation" in data:
        return data["evaluation"], train if train is not None else data
    return data, train


def stage1_summary(evaluation: Mapping[str, Any], *, arch: str, setting: str, seed: int, house_range: str,
                   train: Mapping[str, Any] | None = None, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The record of one evaluation (`EvalResult.to_json()`), with the training facts of `train` (a
    `train_policy.py` summary.json or a DAgger round's result.json: steps, seconds, final BC loss, frames; or a
    committed record's summary.json, whose `train` block is taken as it is) when given. A `house_range` that
    is not one of the evaluation's ranges, or that differs from the one the evaluation names, is a one-line
    `ValueError` (a typo would file the record under the wrong houses)."""
    from agents.evaluation.episodes import EVAL_HOUSE_RANGES

    if house_range not in EVAL_HOUSE_RANGES:
        raise ValueError(f"house range must be one of {', '.join(EVAL_HOUSE_RANGES)}, got {house_range!r}")
    if evaluation.get("house_range", house_range) != house_range:
        raise ValueError(f"the evaluation was played in {evaluation['house_range']!r} houses, not {house_range!r}")
    episodes = evaluation["episodes"]
    n = len(episodes)
    counts = outcomes(episodes)
    pooled = 100.0 * counts["success"] / n if n else 0.0
    summary: dict[str, Any] = {
        "arch": arch, "setting": setting, "seed": int(seed), "split": evaluation["split"],
        "preset": evaluation["preset"], "house_range": house_range, "stages": evaluation["stages"],
        "episodes": n, "sr": round(float(evaluation["sr"]), 2), "spl": round(float(evaluation["spl"]), 2),
        "soft_spl": round(float(evaluation["soft_spl"]), 2), "sr_ci95": wilson_interval(counts["success"], n),
        "sr_pooled": round(pooled, 2), "outcomes": counts,
        "per_category": {c: {"sr": round(v["sr"], 2), "spl": round(v["spl"], 2), "episodes": v["episodes"]}
                         for c, v in evaluation["per_category"].items()},
        "decoding": evaluation.get("decoding"), "decoding_seed": int(evaluation.get("seed") or 0),
        "stop_gate": evaluation.get("stop_gate"),
        "stop_distance": evaluation.get("stop_distance", 0.0),
        "stop_approach": evaluation.get("stop_approach", 0.0),
        "stop_walk": evaluation.get("stop_walk", 0.0),
        "eval_seconds": round(float(evaluation["seconds"]), 1), "eval_steps": evaluation["steps"],
    }
    if train is not None and "sr_ci95" in train and "train" in train:
        # a committed record's summary.json (re-evaluating its checkpoint after `runs/` vanished): its
        # training facts are already in this shape
        summary["train"] = dict(train["train"])
    elif train is not None:
        final = train.get("train_final", {})
        summary["train"] = {"steps": train.get("train_steps"), "seconds": train.get("train_seconds"),
                            "final_bc_loss": final.get("bc_loss"),
                            "final_bc_loss_mean": train.get("train_final_mean", {}).get("bc_loss"),
                            "frames": train.get("train_frames"),
                            "trajectories": train.get("trajectories", train.get("train_trajectories")),
                            "policy_overrides": train.get("policy_overrides")}
    summary.update(extra or {})
    return summary


def write_record(out_dir: str | Path, summary: Mapping[str, Any], evaluation: Mapping[str, Any], command: str
                 ) -> Path:
    """Write a record folder: `summary.json`, `episodes.json` (per-episode results, the keys of EPISODE_KEYS)
    and `command.txt` (stage-1 records here, per-stage ones in `continual.baseline_records`)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = [{k: e.get(k) for k in EPISODE_KEYS} for e in evaluation["episodes"]]
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    (out / "episodes.json").write_text(json.dumps(rows) + "\n")
    (out / "command.txt").write_text(command.strip() + "\n")
    return out


def read_records(root: str | Path) -> list[dict[str, Any]]:
    """Every `summary.json` under `root` (sorted by folder name), each with its folder as `record`."""
    out = []
    for path in sorted(Path(root).glob("*/summary.json")):
        summary = json.loads(path.read_text())
        summary["record"] = path.parent.name
        out.append(summary)
    return out


def write_stage1_record(out_dir: str | Path, summary: Mapping[str, Any], evaluation: Mapping[str, Any],
                        command: str, checkpoint: str | Path | None = None) -> Path:
    """Write the record (`write_record`) of a stage-1 summary that has every REQUIRED key, with a copy of its
    policy `checkpoint` as `policy.pt` when given.

    Why the copy: `runs/` vanishes with the machine, and a checkpoint that is not committed the moment it is
    evaluated cannot be evaluated again, continued (DAgger) or used as a benchmark's stage 1. Every check runs
    before anything is written, so bad input leaves no half record."""
    missing = [k for k in REQUIRED if k not in summary]
    if missing:
        raise ValueError(f"stage-1 summary lacks {', '.join(missing)}")
    path = None if checkpoint is None else Path(checkpoint)
    if path is not None:
        if not path.is_file():
            raise ValueError(f"checkpoint {path} is not a file")
        size = path.stat().st_size
        if size >= MAX_CHECKPOINT_BYTES:
            raise ValueError(f"checkpoint {path} has {size:,} bytes; a record carries one under "
                             f"{MAX_CHECKPOINT_BYTES:,} (leave --checkpoint out)")
    out = write_record(out_dir, summary, evaluation, command)
    if path is not None:
        shutil.copyfile(path, out / CHECKPOINT_NAME)
    return out


def read_stage1_records(root: str | Path) -> list[dict[str, Any]]:
    """Every stage-1 record under `root` (`read_records`)."""
    return read_records(root)


README_HOUSE_RANGES = ("eval",)
"""README shows the benchmark's numbers (eval houses); the selection runs (val, val_unseen, train) are in
benchmarks/stage1/README.md with the rest"""
RECORDS_INDEX = "README.md"
"""the generated index of every record, in the records folder"""


def format_stage1_table(records: Sequence[Mapping[str, Any]], house_ranges: Sequence[str] | None = None) -> str:
    """The markdown table of the records (one row each, sorted by house range, arch, setting, seed): SR with its
    95 % interval, SPL, outcomes, final BC loss, episodes; only those of `house_ranges` when given."""
    header = ("| arch | setting | seed | houses | episodes | SR (95 % CI) | SPL | success / false stop / time-out "
              "| final BC loss | record |\n|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    order = {"eval": 0, "val_unseen": 1, "val": 2, "train": 3}
    chosen = [r for r in records if house_ranges is None or r["house_range"] in house_ranges]
    for r in sorted(chosen, key=lambda r: (order.get(r["house_range"], 4), r["arch"], r["setting"], r["seed"])):
        o = r.get("outcomes", {})
        loss = (r.get("train") or {}).get("final_bc_loss")
        low, high = r["sr_ci95"]
        rows.append(f"| {r['arch']} | {r['setting']} | {r['seed']} | {r['house_range']} | {r['episodes']} | "
                    f"{r['sr']:.1f} ({low:.1f}–{high:.1f}) | {r['spl']:.1f} | "
                    f"{o.get('success', '')} / {o.get('false_stop', '')} / {o.get('timeout', '')} | "
                    f"{'' if loss is None else f'{loss:.2f}'} | `{r.get('record', '')}` |")
    return "\n".join([header, *rows])


TABLE_BLOCK = "stage1-table"
"""README's markers: <!-- stage1-table:start --> ... <!-- stage1-table:end -->"""


def readme_stage1_table(readme: str) -> str:
    """The table between README's stage-1 markers."""
    return generated_block(readme, TABLE_BLOCK)


def replace_readme_stage1_table(readme: str, table: str) -> str:
    return replace_generated_block(readme, TABLE_BLOCK, table)


def records_index(records: Sequence[Mapping[str, Any]]) -> str:
    """benchmarks/stage1/README.md: what a record is, how one is made, and the table of all of them."""
    return "\n".join([
        "# Stage-1 records",
        "",
        "One folder per stage-1 measurement: `summary.json` (arch, setting, seed, split, preset, house range, "
        "episodes, SR, SPL, its 95 % Wilson interval, outcomes, the final BC loss), `episodes.json` (per-episode "
        "results), `command.txt` (the commands that made it) and, for the policies README quotes, `policy.pt`. "
        "A record is made by `python scripts/record_stage1.py` from an evaluation; this file and README's "
        "table (eval houses only) by `python scripts/stage1_table.py --write`. Houses: `eval` is the benchmark; "
        "`val` (unseen houses, train furniture models) and `val_unseen` (unseen houses, the eval houses' "
        "furniture models) are where settings were chosen; `train` shows fitting.",
        "",
        f"<!-- {TABLE_BLOCK}:start -->",
        format_stage1_table(records),
        f"<!-- {TABLE_BLOCK}:end -->",
        "",
    ])

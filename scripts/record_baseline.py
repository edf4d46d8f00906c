"""Turn one evaluation of an agent that learns nothing per stage into a committed per-stage record under
benchmarks/baselines/<name>/, and regenerate README's table of such agents from every record there.

    python scripts/evaluate_policy.py --baseline frontier --split hm3d --preset small --stages 1 2 3 4 \\
        --out runs/frontier.json
    python scripts/record_baseline.py --evaluation runs/frontier.json --name frontier \\
        --setting "open3d map, frontiers scored by the goal detector" \\
        --command "python scripts/evaluate_policy.py ..." --out benchmarks/baselines/frontier_small
    python scripts/record_baseline.py --write-readme        # README's table from benchmarks/baselines/*

Prints the record's per-stage table.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import tyro

from cnav_sapien.cli import run_cli

ROOT = Path(__file__).resolve().parents[1]
RECORDS = ROOT / "benchmarks" / "baselines"


@dataclass
class Args:
    evaluation: Path | None = None
    """evaluation JSON written by evaluate_policy.py --out (all four stages' categories)"""
    name: str | None = None
    """the agent's name in the table (e.g. frontier, forward)"""
    setting: str = ""
    """what it is and how it was configured, in words"""
    command: str = ""
    """the command that made the evaluation"""
    out: Path | None = None
    """record folder (None: benchmarks/baselines/<name>_<preset>)"""
    write_readme: bool = False
    """regenerate README's <!-- baselines-table --> block from benchmarks/baselines/*"""


def main(args: Args) -> None:
    from continual.baseline_records import (
        baseline_summary,
        format_baselines_table,
        read_baseline_records,
        replace_readme_baselines_table,
        write_baseline_record,
    )

    if args.evaluation is not None:
        if not args.name or not args.command:
            raise SystemExit("--evaluation needs --name and --command (what made it)")
        evaluation = json.loads(args.evaluation.read_text())
        summary = baseline_summary(evaluation, name=args.name, setting=args.setting)
        out = args.out or RECORDS / f"{args.name}_{summary['preset']}"
        write_baseline_record(out, summary, evaluation, args.command)
        print(format_baselines_table([{**summary, "record": Path(out).name}]))
    if args.write_readme:
        readme = ROOT / "README.md"
        readme.write_text(replace_readme_baselines_table(readme.read_text(),
                                                         format_baselines_table(read_baseline_records(RECORDS))))
        print(f"wrote README's baselines table ({len(read_baseline_records(RECORDS))} records)")
    if args.evaluation is None and not args.write_readme:
        raise SystemExit("nothing to do: give --evaluation (a record) and/or --write-readme")


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

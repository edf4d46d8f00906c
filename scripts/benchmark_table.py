"""The paper-style table (Avg / Last SR and SPL per arch x method) of runs that already finished.

    python scripts/benchmark_table.py --runs runs/c6          # prints it; writes runs/c6/benchmark.md|csv

Every `<runs>/<run>/results.json` is read and validated; unfinished runs (no results.json) are left out.
Besides the paper's columns (mean over seeds ± 95 % interval) it prints, per run (one row per seed), the
numbers the continual quality bars talk about: SR on old and new categories per stage with their 95 %
intervals, forgetting and the memory of the strategy's buffer vs raw-trajectory replay, and then the issue-6
quality bars per arch, holds / fails / undecided (by the interval of the difference) / not measured, with
their numbers (`continual.quality_bars`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import tyro

from cnav_sapien.cli import run_cli


@dataclass
class Args:
    runs: Path = Path("runs")
    """folder holding run folders"""
    write: bool = True
    """also write benchmark.md and benchmark.csv into the runs folder"""


def _f(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}"


def main(args: Args) -> None:
    from continual.benchmark_table import benchmark_table, find_results, write_benchmark_table
    from continual.intervals import format_ci
    from continual.quality_bars import format_bars
    from continual.results import ResultsError

    results = find_results(args.runs)
    if not results:
        raise ResultsError(f"no finished run (results.json) under {args.runs}")
    markdown, _ = benchmark_table(results)
    print(markdown)
    print("| run | seed | SR old after stage 2 / 3 / 4 | SR new per stage | SoftSPL per stage | forgetting | "
          "buffer bytes | raw replay bytes |")
    print("|---|---|---|---|---|---|---|---|")
    for r in results:
        print(f"| {r.arch} {r.label} | {r.seed} "
              f"| {' / '.join(format_ci(s.sr_old, s.sr_old_ci95) for s in r.stages[1:])} "
              f"| {' / '.join(format_ci(s.sr_new, s.sr_new_ci95) for s in r.stages)} "
              f"| {' / '.join(_f(s.soft_spl) for s in r.stages)} "
              f"| {_f(r.forgetting)} | {r.memory.buffer_bytes:,} | {r.memory.raw_replay_bytes:,} |")
    print()
    print(format_bars(results))
    if args.write:
        for path in write_benchmark_table(results, args.runs):
            print(f"written: {path}")


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

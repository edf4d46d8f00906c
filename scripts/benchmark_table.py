"""The paper-style table (Avg / Last SR and SPL per arch x method) of runs that already finished.

    python scripts/benchmark_table.py --runs runs/c6          # prints it; writes runs/c6/benchmark.md|csv

Every `<runs>/<run>/results.json` is read and validated; unfinished runs (no results.json) are left out.
Besides the paper's columns it prints, per run, the numbers the continual quality bars talk about: SR on
old categories per stage, forgetting and the memory of the strategy's buffer vs raw-trajectory replay, and
then the issue-6 quality bars per arch, met / not met / not measured with their numbers
(`continual.quality_bars`).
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
    from continual.quality_bars import format_bars
    from continual.results import ResultsError

    results = find_results(args.runs)
    if not results:
        raise ResultsError(f"no finished run (results.json) under {args.runs}")
    markdown, _ = benchmark_table(results)
    print(markdown)
    print("| run | SR old after stage 2 / 3 / 4 | SR new per stage | SoftSPL per stage | forgetting | "
          "buffer bytes | raw replay bytes |")
    print("|---|---|---|---|---|---|---|")
    for r in results:
        d = r.to_json()
        stages = d["stages"]
        print(f"| {r.arch} {r.method}{'+' + '+'.join(r.ablations) if r.ablations else ''} "
              f"| {' / '.join(_f(s['sr_old']) for s in stages[1:])} "
              f"| {' / '.join(_f(s['sr_new']) for s in stages)} "
              f"| {' / '.join(_f(s.get('soft_spl')) for s in stages)} "
              f"| {_f(d['forgetting'])} | {d['memory']['buffer_bytes']:,} | {d['memory']['raw_replay_bytes']:,} |")
    print()
    print(format_bars(results))
    if args.write:
        for path in write_benchmark_table(results, args.runs):
            print(f"written: {path}")


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

"""Commit a finished continual run to the benchmark: benchmarks/<split>-<preset>/<run>/ (records only).

    python scripts/commit_run.py runs/bev__finetune__hm3d__small__0 \
        --command "python scripts/run_benchmark.py --archs bev --methods finetune --preset small --seeds 0"
    python scripts/benchmark_table.py --runs benchmarks/hm3d-small --write-readme   # then README's tables

Copies results.json, config.json, each stage's evaluation.json and done.json and the command (no checkpoints,
no features), and rewrites the folder's README.md; a different run already committed under the same name is
refused without --force.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import tyro

from cnav_sapien.cli import run_cli


@dataclass
class Args:
    runs: tyro.conf.Positional[tuple[Path, ...]]
    """finished run folders to commit"""
    command: str
    """the command that made the run(s)"""
    to: Path = Path("benchmarks")
    """benchmarks folder; each run goes to <to>/<split>-<preset>/<run folder name>/"""
    force: bool = False
    """replace a different run already committed under the same name"""


def main(args: Args) -> None:
    from continual.benchmark_commit import commit_run

    for run_dir in args.runs:
        print(f"committed: {commit_run(run_dir, args.to, command=args.command, force=args.force)}")


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

"""Commit a finished continual run to the benchmark: benchmarks/<split>-<preset>/<run>/ (records only).

    python scripts/commit_run.py runs/bev__finetune__hm3d__small__0 \
        --command "python scripts/run_benchmark.py --archs bev --methods finetune --preset small --seeds 0"
    python scripts/benchmark_table.py --runs benchmarks/hm3d-small --write-readme   # then README's tables

Copies results.json, config.json, each stage's evaluation.json and done.json and the command (no checkpoints,
no features), and rewrites the folder's README.md; a different run already committed under the same name is
refused without --force. Committing a finished run removes its progress commit.

An unfinished run whose machine will not last (a session's end) is kept with --in-progress: its finished
stages' records and the last finished stage's policy and strategy state go to
benchmarks/in-progress/<split>-<preset>/<run>/ (continual/progress_commit.py), and the grid command with
--committed benchmarks/<split>-<preset> restores it on the next machine and continues after that stage:

    python scripts/commit_run.py --in-progress runs/bev__lwf__hm3d__small__0__s1policy --command "<grid command>"
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import tyro

from cnav_sapien.cli import run_cli


@dataclass
class Args:
    runs: tyro.conf.Positional[tuple[Path, ...]]
    """run folders to commit (finished ones; with --in-progress also unfinished ones, as progress)"""
    command: str
    """the command that made the run(s)"""
    to: Path = Path("benchmarks")
    """benchmarks folder; each run goes to <to>/<split>-<preset>/<run folder name>/"""
    force: bool = False
    """replace a different run already committed under the same name (with --in-progress: a progress commit of
    another configuration or with more finished stages)"""
    in_progress: bool = False
    """commit an unfinished run's finished stages (with the last one's checkpoint) as progress to resume from on
    another machine, instead of refusing it (a finished run is committed as always)"""


def main(args: Args) -> None:
    from continual.benchmark import run_finished_folder
    from continual.benchmark_commit import commit_run
    from continual.progress_commit import commit_progress, finished_stages

    for run_dir in args.runs:
        if args.in_progress and not run_finished_folder(run_dir):
            dest = commit_progress(run_dir, args.to, command=args.command, force=args.force)
            print(f"progress committed ({finished_stages(dest)} finished stages): {dest}")
        else:
            print(f"committed: {commit_run(run_dir, args.to, command=args.command, force=args.force)}")


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

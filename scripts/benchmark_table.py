"""The paper-style table (Avg / Last SR and SPL per arch x method) of runs that already finished.

    python scripts/benchmark_table.py --runs runs/c6          # prints it; writes runs/c6/benchmark.md|csv
    python scripts/benchmark_table.py --runs benchmarks/hm3d-small --write-readme   # README's generated block
    python scripts/benchmark_table.py --runs benchmarks/hm3d-small --json           # the same, as JSON

Every `<runs>/<run>/results.json` is read and validated; unfinished runs (no results.json) are left out.
Besides the paper's columns (mean over seeds ± 95 % interval) it prints, per run (one row per seed), the
numbers the continual quality bars talk about: SR on old and new categories per stage with their 95 %
intervals, forgetting and the memory of the strategy's buffer vs raw-trajectory replay, and then the issue-6
quality bars per arch, holds / fails / undecided (by the interval of the difference) / unmeasured, with
their numbers (`continual.quality_bars`), and last the paper's five claims (`continual.claims`: paper value,
ours with its 95 % interval, verdict).

--json prints only {"runs", "methods": [per method and arch its seeds, runs and mean ± interval of Avg, Last
and per-stage SR / SPL], "claims": [each with its verdict, the difference and interval it rests on, the
paper's value and which methods are present or missing]} and writes nothing; a folder without finished runs
gives no methods and every claim "unmeasured". --write-readme replaces README's block between the
continual-benchmark markers with the results and claims tables of the (split, preset) folder
(`benchmarks/hm3d-small`: hm3d, small) and draws the same numbers into `<runs>/sr_per_stage.png`
(`continual.benchmark_plot`); tests/test_benchmark_claims.py checks that README and the figure are current.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

from cnav_sapien.cli import run_cli


@dataclass
class Args:
    runs: Path = Path("runs")
    """folder holding run folders"""
    write: bool = True
    """also write benchmark.md and benchmark.csv into the runs folder"""
    json: bool = False
    """print the methods and claims as JSON (nothing else, no files written)"""
    write_readme: bool = False
    """replace README's continual-benchmark block with this folder's tables (its name says split-preset)"""
    readme: Path = Path("README.md")
    """README that --write-readme edits"""
    resample: Literal["episodes", "houses"] = "episodes"
    """the bootstrap's unit: episodes (and seeds), as every table and README; houses: print only the quality bars
    and the claims with the evaluation houses drawn instead of episodes (continual.intervals.HouseBootstrap), a
    sensitivity read of how far the verdicts carry to other houses (with --json: the claims only)"""


def _f(v: float | None) -> str:
    return "-" if v is None else f"{v:.1f}"


def main(args: Args) -> None:
    import json

    from continual.benchmark_table import (
        BENCHMARK_PNG,
        README_BLOCK,
        benchmark_document,
        benchmark_table,
        claims_by_arch,
        claims_markdown,
        find_runs,
        readme_benchmark_block,
        run_commands,
        write_benchmark_table,
    )
    from continual.intervals import format_ci
    from continual.quality_bars import format_bars
    from continual.results import ResultsError
    from continual.tables import replace_generated_block

    named = find_runs(args.runs)
    source = args.runs.as_posix()
    if args.resample == "houses":
        _print_house_resampled(named, args)
        return
    if args.json:
        print(json.dumps(benchmark_document(named, source), indent=2, ensure_ascii=False))
        return
    if args.write_readme:
        split, _, preset = args.runs.name.partition("-")
        if not preset:
            raise ResultsError(f"--write-readme needs a benchmark folder named <split>-<preset>, got {args.runs}")
        from continual.baseline_records import read_baseline_records

        baselines = read_baseline_records(Path(__file__).resolve().parents[1] / "benchmarks" / "baselines")
        block = readme_benchmark_block(named, source, split=split, preset=preset, baselines=baselines,
                                       commands=run_commands(args.runs))
        args.readme.write_text(replace_generated_block(args.readme.read_text(), README_BLOCK, block))
        print(block)
        print(f"written: {args.readme}")
        if named:
            from continual.baseline_records import zero_shot_summaries
            from continual.benchmark_plot import plot_benchmark
            from continual.benchmark_table import method_summaries

            zero_shot = zero_shot_summaries(baselines, split=split, preset=preset)
            print(f"written: {plot_benchmark(method_summaries(named), args.runs / BENCHMARK_PNG, zero_shot)}")
        return
    results = [run for _, run in named]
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
    print()
    print(claims_markdown([claim for _, _, claim in claims_by_arch(named)]))
    if args.write:
        for path in write_benchmark_table(results, args.runs):
            print(f"written: {path}")


def _print_house_resampled(named, args: Args) -> None:
    """The quality bars and the claims with houses resampled (`--resample houses`)."""
    import json

    from continual.benchmark_table import claims_by_arch, claims_markdown, episode_houses
    from continual.intervals import HouseBootstrap
    from continual.quality_bars import format_bars
    from continual.results import ResultsError

    if args.write_readme:
        raise ResultsError("--write-readme writes the episode bootstrap's tables; leave out --resample houses")
    houses = episode_houses(args.runs)
    if not houses:
        raise ResultsError(f"no stage evaluation records (stage_<k>/evaluation.json) under {args.runs}: no houses "
                           "to resample")
    claims = claims_by_arch(named, HouseBootstrap(houses))
    if args.json:
        print(json.dumps({"runs": args.runs.as_posix(), "resample": "houses",
                          "houses": len(set(houses.values())),
                          "claims": [{**c.to_json(), "split": sp, "preset": pr} for sp, pr, c in claims]},
                         indent=2, ensure_ascii=False))
        return
    print(f"Resampling the {len(set(houses.values()))} evaluation houses (with seeds), not episodes:\n")
    print(format_bars([run for _, run in named], HouseBootstrap(houses)))
    print()
    print(claims_markdown([claim for _, _, claim in claims]))


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

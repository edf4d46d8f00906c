"""Several continual runs and the paper-style table (Avg / Last SR and SPL per arch x method).

    python scripts/run_benchmark.py                     # transformer x (finetune, cnav) on tiny: minutes
    python scripts/run_benchmark.py --archs rnn transformer --methods finetune replay cnav --preset small --yes
    python scripts/run_benchmark.py --archs rnn --methods cnav cnav:no_kd cnav:no_fr cnav:uniform --epochs 25
    python scripts/run_benchmark.py --archs bev --methods finetune replay cnav --seeds 0 1 2 --ray   # Ray tasks

A grid estimated to take longer than --max-minutes (or with no estimate: the paper preset) prints its
estimate and stops unless --yes. With --ray (the optional extra: pip install 'cnav-sapien[ray]') every run is
a Ray task on a local Ray, or on the cluster of --ray-address; finished runs are skipped and a failed run is
reported while the others go on (exit status 1 after the table of the finished ones).

The options after the grid's are `continual.runner.RunConfig`'s, shared by every run (`agents.config`).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, fields

from agents.config import BcOptions, DataOptions, DecodingOptions, EvalOptions, TrainOptions, cli_config
from cnav_sapien.cli import run_cli


@dataclass
class GridCore:
    archs: tuple[str, ...] = ("transformer",)
    """decoders to run: rnn, transformer, bev, llm"""
    methods: tuple[str, ...] = ("finetune", "cnav")
    """continual methods to run (rnn + lora is skipped: the paper reports none); cnav ablations after a colon,
    e.g. cnav:no_kd cnav:uniform; strategies of other packages by entry point name or package.module:Class"""
    seeds: tuple[int, ...] = (0,)
    """training seeds (the evaluation episodes are the same for every seed); cells give the mean over them with
    a 95 % interval over episodes and seeds, reports keep one row per seed"""


@dataclass
class Grid:
    out: str = "runs"
    """runs folder"""
    yes: bool = False
    """run a grid estimated to take longer than --max-minutes"""
    max_minutes: float = 60.0
    """the longest estimated grid that runs without --yes"""
    workers: int = 1
    """runs in parallel processes (without --ray)"""
    share_first_stage: bool = False
    """train stage 1 once per arch and seed (plain BC for every method) and let the other methods adopt it"""
    first_stage_policy: str | None = None
    """a stage-1 checkpoint every run starts from instead of training stage 1 (run_stages.py's
    --first-stage-policy); {seed} and {arch} are filled in per run, e.g.
    benchmarks/stage1/<name>_s{seed}_eval/policy.pt; with --share-first-stage it is evaluated once per seed"""
    first_stage_from: str | None = None
    """a finished run folder every run adopts stage 1 from (run_stages.py's --first-stage-from); {seed} and
    {arch} are filled in per run; with --first-stage-policy a committed run of another method serves, e.g.
    benchmarks/hm3d-small/bev__replay__hm3d__small__{seed}__s1policy: the checkpoint is not evaluated again"""
    committed: str | None = None
    """a folder of committed runs (scripts/commit_run.py), e.g. benchmarks/hm3d-small: the grid's runs found
    there are skipped and tabulated from there (with --share-first-stage a committed run is its seed's stage-1
    source), so the same grid command resumes from what is committed on a machine whose runs/ is gone; an
    unfinished run's progress commit (scripts/commit_run.py --in-progress, in benchmarks/in-progress/hm3d-small)
    is restored into --out first and the run continues after its last committed stage"""
    ray: bool = False
    """run the grid as Ray tasks on a local Ray started on this machine (needs pip install 'cnav-sapien[ray]')"""
    ray_address: str | None = None
    """join this running Ray cluster instead (e.g. auto or <head-ip>:6379; implies --ray); every node needs
    cnav-sapien installed and the data and runs folders at the same paths"""
    ray_cpus: int | None = None
    """CPUs of the local Ray (None: all of this machine's)"""
    cpus_per_run: float | None = None
    """CPUs each Ray task asks for (None: the run's torch threads / eval or collect workers, 1)"""


@dataclass
class Options(Grid, DecodingOptions, EvalOptions, BcOptions, TrainOptions, DataOptions, GridCore):
    """The grid, then what every run of it shares (the `RunConfig` fields the grid does not set)."""


def main(opts: Options) -> None:
    from continual.benchmark import GridFailures, run_benchmark
    from continual.runner import RunConfig

    grid = {f.name for f in (*fields(GridCore), *fields(Grid))}
    base = RunConfig(**{f.name: getattr(opts, f.name) for f in fields(opts) if f.name not in grid})
    try:
        out_dir = run_benchmark(list(opts.archs), list(opts.methods), split=opts.split, preset=opts.preset,
                                seeds=list(opts.seeds), workers=opts.workers, out=opts.out, base=base,
                                share_first_stage=opts.share_first_stage, ray=opts.ray,
                                ray_address=opts.ray_address, ray_cpus=opts.ray_cpus,
                                cpus_per_run=opts.cpus_per_run, max_minutes=None if opts.yes else opts.max_minutes,
                                first_stage_policy=opts.first_stage_policy, first_stage_from=opts.first_stage_from,
                                committed=opts.committed)
    except GridFailures as e:
        if e.out_dir is not None:
            print((e.out_dir / "benchmark.md").read_text())
            print(f"written: {e.out_dir} (finished runs only)")
        for name, error in e.failures.items():
            print(f"failed: {name}: {error}", file=sys.stderr)
        sys.exit(1)
    print((out_dir / "benchmark.md").read_text())
    print(f"written: {out_dir}")


if __name__ == "__main__":
    run_cli(main, cli_config(Options, description=__doc__))

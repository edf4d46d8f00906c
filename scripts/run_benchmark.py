"""Several continual runs and the paper-style table (Avg / Last SR and SPL per arch x method).

    python scripts/run_benchmark.py --archs rnn transformer --methods finetune replay cnav --preset small
    python scripts/run_benchmark.py --archs rnn --methods cnav cnav:no_kd cnav:no_fr cnav:uniform --epochs 25
    python scripts/run_benchmark.py --archs bev --methods finetune replay cnav --seeds 0 1 2 --ray   # Ray tasks

With --ray (the optional extra: pip install 'cnav-sapien[ray]') every run is a Ray task on a local Ray, or on
the cluster of --ray-address; finished runs are skipped and a failed run is reported while the others go on
(exit status 1 after the table of the finished ones).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import tyro

from cnav_sapien.cli import run_cli
from continual.cli_options import DecodingOptions, DemoOptions, TrainingOptions


@dataclass
class Args(TrainingOptions, DemoOptions, DecodingOptions):
    archs: tuple[str, ...] = ("rnn", "transformer", "bev", "llm")
    """decoders to run"""
    methods: tuple[str, ...] = ("finetune", "lora", "lwf", "merge", "replay", "cnav")
    """continual methods to run (rnn + lora is skipped: the paper reports none); cnav ablations after a colon,
    e.g. cnav:no_kd cnav:uniform; strategies of other packages by entry point name or package.module:Class"""
    split: str = "hm3d"
    """category split"""
    preset: str = "small"
    """tiny, small, paper"""
    seeds: tuple[int, ...] = (0,)
    """training seeds (the evaluation episodes are the same for every seed); cells give the mean over them with
    a 95 % interval over episodes and seeds, reports keep one row per seed"""
    workers: int = 1
    """runs in parallel processes (without --ray)"""
    ray: bool = False
    """run the grid as Ray tasks on a local Ray started on this machine (needs pip install 'cnav-sapien[ray]')"""
    ray_address: str | None = None
    """join this running Ray cluster instead (e.g. auto or <head-ip>:6379; implies --ray); every node needs
    cnav-sapien installed and the data and runs folders at the same paths"""
    ray_cpus: int | None = None
    """CPUs of the local Ray (default: all of this machine's)"""
    cpus_per_run: float | None = None
    """CPUs each Ray task asks for (default: the run's torch threads / eval or collect workers, 1)"""
    out: str = "runs"
    """runs folder"""
    epochs: int | None = None
    """BC epochs per stage (default: the preset's)"""
    eval_episodes_per_category: int | None = None
    """evaluate at most this many episodes per seen category after each stage (default: all of the preset's)"""
    share_first_stage: bool = False
    """train stage 1 once per arch and seed (plain BC for every method) and let the other methods adopt it"""


def main(args: Args) -> None:
    from continual.benchmark import GridFailures, run_benchmark
    from continual.runner import RunConfig

    base = RunConfig(epochs=args.epochs, eval_episodes_per_category=args.eval_episodes_per_category,
                     demo_noise=args.demo_noise, demo_expert=args.demo_expert, backbones=args.backbones,
                     length_buckets=args.length_buckets, policy_overrides=args.policy_overrides(),
                     **args.decoding_kwargs())
    try:
        out_dir = run_benchmark(list(args.archs), list(args.methods), split=args.split, preset=args.preset,
                                seeds=list(args.seeds), workers=args.workers, out=args.out, base=base,
                                share_first_stage=args.share_first_stage, ray=args.ray,
                                ray_address=args.ray_address, ray_cpus=args.ray_cpus,
                                cpus_per_run=args.cpus_per_run)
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
    run_cli(main, tyro.cli(Args))

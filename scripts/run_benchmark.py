"""Several continual runs and the paper-style table (Avg / Last SR and SPL per arch x method).

    python scripts/run_benchmark.py --archs rnn transformer --methods finetune replay cnav --preset small
    python scripts/run_benchmark.py --archs rnn --methods cnav cnav:no_kd cnav:no_fr cnav:uniform --epochs 25
"""

from __future__ import annotations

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
    e.g. cnav:no_kd cnav:uniform"""
    split: str = "hm3d"
    """category split"""
    preset: str = "small"
    """tiny, small, paper"""
    seeds: tuple[int, ...] = (0,)
    """seeds; cells average over them"""
    workers: int = 1
    """runs in parallel processes"""
    out: str = "runs"
    """runs folder"""
    epochs: int | None = None
    """BC epochs per stage (default: the preset's)"""
    eval_episodes_per_category: int | None = None
    """evaluate at most this many episodes per seen category after each stage (default: all of the preset's)"""
    share_first_stage: bool = False
    """train stage 1 once per arch and seed (plain BC for every method) and let the other methods adopt it"""


def main(args: Args) -> None:
    from continual.benchmark import run_benchmark
    from continual.runner import RunConfig

    base = RunConfig(epochs=args.epochs, eval_episodes_per_category=args.eval_episodes_per_category,
                     demo_noise=args.demo_noise, demo_expert=args.demo_expert, backbones=args.backbones,
                     length_buckets=args.length_buckets, policy_overrides=args.policy_overrides(),
                     **args.decoding_kwargs())
    out_dir = run_benchmark(list(args.archs), list(args.methods), split=args.split, preset=args.preset,
                            seeds=list(args.seeds), workers=args.workers, out=args.out, base=base,
                            share_first_stage=args.share_first_stage)
    print((out_dir / "benchmark.md").read_text())
    print(f"written: {out_dir}")


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

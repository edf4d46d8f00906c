"""Several continual runs and the paper-style table (Avg / Last SR and SPL per arch x method).

    python scripts/run_benchmark.py --archs rnn transformer --methods finetune replay cnav --preset small
"""

from __future__ import annotations

from dataclasses import dataclass

import tyro

from cnav_sapien.cli import run_cli


@dataclass
class Args:
    archs: tuple[str, ...] = ("rnn", "transformer", "bev", "llm")
    """decoders to run"""
    methods: tuple[str, ...] = ("finetune", "lora", "lwf", "merge", "replay", "cnav")
    """continual methods to run (rnn + lora is skipped: the paper reports none)"""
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


def main(args: Args) -> None:
    from continual.benchmark import run_benchmark

    out_dir = run_benchmark(list(args.archs), list(args.methods), split=args.split, preset=args.preset,
                            seeds=list(args.seeds), workers=args.workers, out=args.out)
    print((out_dir / "benchmark.md").read_text())
    print(f"written: {out_dir}")


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

"""Train one architecture on one stage by behaviour cloning and evaluate it in unseen houses.

    python scripts/train_policy.py --arch transformer --split hm3d --stage 1 --preset small
"""

from __future__ import annotations

from dataclasses import dataclass

import tyro

from cnav_sapien.cli import run_cli
from continual.cli_options import DecodingOptions, DemoOptions, TrainingOptions


@dataclass
class Args(TrainingOptions, DemoOptions, DecodingOptions):
    arch: str = "transformer"
    """decoder: rnn, transformer, bev, llm"""
    split: str = "hm3d"
    """category split: hm3d or mp3d"""
    stage: int = 1
    """stage whose categories are trained and evaluated (1-4)"""
    preset: str = "tiny"
    """tiny, small, paper"""
    seed: int = 0
    """seed of training and evaluation"""
    out: str = "runs"
    """where the policy and summary.json go"""
    epochs: int | None = None
    """BC epochs (default: the preset's)"""
    max_train_steps: int | None = None
    """cap on optimiser steps (default: the preset's)"""
    batch_size: int | None = None
    """trajectories per batch (default: the preset's; the paper's 32 for small and paper)"""
    collect_workers: int = 1
    """worker processes collecting demonstrations"""
    eval_workers: int = 1
    """worker processes evaluating episodes"""
    eval_episodes_per_category: int | None = None
    """evaluate at most this many episodes per category"""
    baselines: bool = True
    """also evaluate the random and forward-until-blocked baselines"""
    eval_house_range: str = "eval"
    """eval (unseen houses: the benchmark) or val (unseen houses, train furniture: for choosing settings)"""
    random_start: float = 0.0
    """probability that a training trajectory starts at a random frame, pose re-expressed from there (0: off)"""
    holdout_houses: int = 0
    """hold the demonstrations of this many train houses out of training; their teacher-forced BC loss is
    measured every --validate-every steps and the weights with the lowest one are kept (0: off, the paper's)"""
    validate_every: int | None = None
    """steps between the held-out checks (default: once per epoch)"""


def main(args: Args) -> None:
    from agents.single_stage import SingleStageConfig, train_single_stage
    from continual.tables import format_single_stage_table

    summary = train_single_stage(SingleStageConfig(
        arch=args.arch, split=args.split, stage=args.stage, preset=args.preset, seed=args.seed, out=args.out,
        epochs=args.epochs, max_train_steps=args.max_train_steps, batch_size=args.batch_size,
        collect_workers=args.collect_workers, demo_noise=args.demo_noise, demo_expert=args.demo_expert,
        length_buckets=args.length_buckets,
        eval_workers=args.eval_workers,
        eval_episodes_per_category=args.eval_episodes_per_category, baselines=args.baselines,
        backbones=args.backbones, random_start=args.random_start, eval_house_range=args.eval_house_range,
        holdout_houses=args.holdout_houses, validate_every=args.validate_every,
        policy_overrides=args.policy_overrides(), **args.decoding_kwargs()))
    print(format_single_stage_table(summary))


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

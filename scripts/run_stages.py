"""One continual ObjectNav experiment over four stages (collects demos if missing; resumable).

    python scripts/run_stages.py --arch llm                       # C-Nav, hm3d split, tiny preset
    python scripts/run_stages.py --arch transformer --method finetune --preset small
    python scripts/run_stages.py --arch rnn --method cnav --ablation no_kd --stage-order 4 3 2 1
    python scripts/run_stages.py --arch bev --method my_project.strategies:AnchorStrategy   # your own strategy
"""

from __future__ import annotations

from dataclasses import dataclass

import tyro

from cnav_sapien.cli import run_cli
from continual.cli_options import DecodingOptions, DemoOptions, TrainingOptions


@dataclass
class Args(TrainingOptions, DemoOptions, DecodingOptions):
    arch: str = "llm"
    """decoder: rnn, transformer, bev, llm"""
    method: str = "cnav"
    """finetune, lora, lwf, merge, replay, cnav, joint, a strategy installed in the entry point group
    cnav_sapien.strategies, or package.module:Class (docs/continual.md, "Write your own strategy")"""
    ablation: tuple[str, ...] = ()
    """C-Nav ablations: no_kd, no_fr, full, uniform, lof, cluster, frozen_encoder"""
    split: str = "hm3d"
    """category split: hm3d (3/1/1/1) or mp3d (12/3/3/3)"""
    preset: str = "tiny"
    """tiny (minutes), small (CPU benchmark), paper (GPU scale)"""
    stage_order: tuple[int, ...] = (1, 2, 3, 4)
    """order in which the four stages are learned (a permutation of 1 2 3 4)"""
    seed: int = 0
    """seed of training, sampling and evaluation"""
    out: str = "runs"
    """runs folder; the run goes to <out>/<arch>__<method>__<split>__<preset>__<seed>"""
    run_name: str | None = None
    """override the run folder's name"""
    epochs: int | None = None
    """BC epochs per stage (default: the preset's)"""
    max_train_steps: int | None = None
    """cap on optimiser steps per stage (default: the preset's)"""
    batch_size: int | None = None
    """trajectories per batch (default: the preset's; the paper's 32 for small and paper)"""
    collect_workers: int = 1
    """worker processes collecting demonstrations"""
    eval_workers: int = 1
    """worker processes evaluating episodes"""
    eval_episodes_per_category: int | None = None
    """evaluate at most this many episodes per category (default: all of the preset's)"""
    random_start: float = 0.0
    """probability that a training trajectory starts at a random frame, pose re-expressed from there (0: off)"""
    first_stage_from: str | None = None
    """a run folder of the same configuration but another method whose finished stage 1 this run adopts
    instead of training it again (stage 1 is plain BC for every method); done.json records it"""
    first_stage_policy: str | None = None
    """a policy checkpoint (e.g. a DAgger round's policy.pt) that stands in for stage 1: evaluated, the
    method's stage-1 hooks run on it, no training; it must match the run's arch, policy options (e.g.
    --goal-cues) and backbones; its sha256 is part of the run's identity, its name gets the
    suffix __s1policy"""


def main(args: Args) -> None:
    from continual.runner import RunConfig, run_stages
    from continual.tables import format_results_table

    cfg = RunConfig(arch=args.arch, method=args.method, ablations=args.ablation, split=args.split,
                    preset=args.preset, stage_order=args.stage_order, seed=args.seed, out=args.out,
                    run_name=args.run_name, epochs=args.epochs, max_train_steps=args.max_train_steps,
                    batch_size=args.batch_size, collect_workers=args.collect_workers, demo_noise=args.demo_noise,
                    demo_expert=args.demo_expert, length_buckets=args.length_buckets,
                    eval_workers=args.eval_workers,
                    eval_episodes_per_category=args.eval_episodes_per_category, backbones=args.backbones,
                    random_start=args.random_start, first_stage_from=args.first_stage_from,
                    first_stage_policy=args.first_stage_policy,
                    policy_overrides=args.policy_overrides(), **args.decoding_kwargs())
    results = run_stages(cfg)
    print(format_results_table(results))


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

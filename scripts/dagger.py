"""DAgger from a behaviour-cloned checkpoint: roll it out in train houses, label its states with the expert,
train on demonstrations + labelled states, evaluate; repeat for --rounds (resumable).

    python scripts/dagger.py --checkpoint runs/x/single__bev__hm3d__stage1__small__0/policy.pt \\
        --preset small --stage 1 --demo-expert search --length-buckets 8 --episodes-per-category 150 \\
        --collect-workers 2 --eval-workers 2 --out runs/dagger_bev

Evaluates on validation houses unless --eval-house-range eval (choose settings on validation houses).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import tyro

from cnav_sapien.cli import run_cli
from continual.cli_options import DemoOptions


@dataclass
class Args(DemoOptions):
    checkpoint: str = "policy.pt"
    """behaviour-cloned policy to start from (scripts/train_policy.py writes one)"""
    split: str = "hm3d"
    """category split: hm3d or mp3d"""
    stage: int = 1
    """stage whose train houses are rolled out in and whose demonstrations are trained on"""
    preset: str = "tiny"
    """tiny, small, paper"""
    rounds: int = 1
    """DAgger rounds (each: collect with the current policy, train, evaluate)"""
    beta: float = 0.0
    """probability of executing the expert's action at a step while collecting (0: pure on-policy)"""
    continue_on_false_stop: bool = True
    """while collecting, execute the expert's action where the policy stops and the expert would not"""
    episodes_per_category: int | None = None
    """train episodes rolled out per category and round, spread over the houses (default: all)"""
    max_steps: int | None = None
    """actions per collected episode at most (default: the preset's evaluation limit)"""
    epochs: int = 5
    """epochs over demonstrations + all labelled states, per round, from the previous round's weights"""
    batch_size: int | None = None
    """trajectories per batch (default: the preset's)"""
    lr: float | None = None
    """peak learning rate (default: the paper's)"""
    length_buckets: int = 0
    """sort training batches by trajectory length in groups of this many batches (0: off)"""
    backbones: str | None = None
    """folder of the backbone weights the checkpoint was trained on (default: the shipped ones)"""
    collect_workers: int = 1
    """worker processes rolling out the policy"""
    eval_workers: int = 1
    """worker processes evaluating it"""
    eval_house_range: str = "val"
    """val (validation houses: for choosing settings) or eval (unseen eval houses: the benchmark)"""
    eval_episodes_per_category: int | None = None
    """evaluate at most this many episodes per category"""
    seed: int = 0
    """seed of training and of the beta mixture"""
    out: str = "runs/dagger"
    """run folder (config.json, round_<r>/...); rerunning it resumes"""
    json: bool = False
    """print the summary as JSON instead of the table"""


def main(args: Args) -> None:
    from agents.dagger import DaggerConfig, format_dagger_table, run_dagger

    cfg = DaggerConfig(**{k: v for k, v in vars(args).items() if k != "json"})
    summary = run_dagger(cfg)
    print(json.dumps(summary) if args.json else format_dagger_table(summary))


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

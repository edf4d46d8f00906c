"""How well a checkpoint fits its stage's demonstrations when fed their own observations (no closed loop).

    python scripts/teacher_forcing.py --checkpoint runs/x/single__bev__hm3d__stage1__small__0/policy.pt \\
        --preset small --stage 1 --demo-expert search

Prints per-step accuracy, accuracy on inflection steps, BC loss, and the shares of trajectories whose final
stop is predicted / that have a premature stop. Compare with `evaluate_policy.py --house-range train` (the
same episodes in closed loop) to tell compounding errors from not fitting the data.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import tyro

from agents.config import DataOptions
from cnav_sapien.cli import run_cli


@dataclass
class Args(DataOptions):
    preset: str = "small"
    """tiny (minutes), small (CPU benchmark), paper (GPU scale): cnav_sapien.presets"""
    checkpoint: Path = Path("policy.pt")
    """policy checkpoint written by agents.bc.save_policy"""
    stage: int = 1
    """stage whose demonstrations are scored"""
    backbones: str | None = None
    """folder of the backbone weights the checkpoint was trained on (None: assets/backbones_efficientnet)"""
    limit: int | None = None
    """score only the first this many trajectories"""
    batch_size: int = 32
    """trajectories per forward pass"""
    json: bool = False
    """print the metrics as JSON"""


def main(args: Args) -> None:
    import torch

    from agents.batches import TrajectoryBatches
    from agents.bc import load_policy, teacher_forced_metrics
    from agents.training import StageDataConfig, load_backbones_for, resolve_demo_noise, stage_features
    from cnav_sapien.presets import get_preset

    torch.set_num_threads(1)
    policy = load_policy(args.checkpoint)
    cfg = StageDataConfig(arch=policy.arch, split=args.split, preset=args.preset, backbones=args.backbones,
                          demo_noise=resolve_demo_noise(args.demo_noise, get_preset(args.preset)),
                          demo_expert=args.demo_expert, collect_workers=args.collect_workers,
                          library=args.library)
    backbones = load_backbones_for(cfg)
    if (policy.config.rgb_dim, policy.config.depth_dim) != (backbones.rgb_dim, backbones.depth_dim):
        raise ValueError(f"{args.checkpoint} takes features of size {policy.config.rgb_dim}/{policy.config.depth_dim}, "
                         f"the backbones give {backbones.rgb_dim}/{backbones.depth_dim} (pass its --backbones)")
    trajectories = list(stage_features(cfg, args.stage, backbones).iter_trajectories())[:args.limit]
    metrics = teacher_forced_metrics(policy, TrajectoryBatches(trajectories, args.batch_size,
                                                               generator=torch.Generator().manual_seed(0)))
    if args.json:
        print(json.dumps(metrics))
        return
    print(f"{args.checkpoint}: {metrics['trajectories']} trajectories, {metrics['steps']} steps of "
          f"{args.split} stage {args.stage} ({args.preset}, {args.demo_expert} expert), teacher-forced")
    for key in ("accuracy", "inflection_accuracy", "final_stop_predicted", "premature_stop"):
        print(f"  {key:22s} {100 * metrics[key]:6.1f} %")
    print(f"  {'bc_loss':22s} {metrics['bc_loss']:8.3f}")


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

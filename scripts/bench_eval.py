"""Closed-loop evaluation steps/s of a policy next to the raw render + encode rate of the same process, and
where the loop's time goes (env resets and house rebuilds, encoder, bev map, policy, env steps, pictures,
Python between them).

    LP_NUM_THREADS=1 python scripts/bench_eval.py --json
    LP_NUM_THREADS=1 python scripts/bench_eval.py --baseline frontier --preset small --episodes 4

Default policy: the committed stage-1 bev checkpoint (benchmarks/stage1/bev_effnet_search_cues_s0_eval) on the
default backbones. Target (issue 21): closed-loop steps/s >= 0.8 x 1 / (1 / render + 1 / encode).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import tyro

from cnav_sapien.cli import run_cli

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CHECKPOINT = ROOT / "benchmarks" / "stage1" / "bev_effnet_search_cues_s0_eval" / "policy.pt"


@dataclass
class Args:
    checkpoint: Path | None = None
    """policy checkpoint (None: the committed stage-1 bev checkpoint, unless --baseline)"""
    baseline: str | None = None
    """a policy without learning instead (random, forward, frontier)"""
    backbones: Path | None = None
    """backbone folder the checkpoint was trained on (None: the default backbones)"""
    split: str = "hm3d"
    preset: str = "tiny"
    episodes: int = 8
    """stage-1 eval episodes played (the first in file order)"""
    max_steps: int = 100
    """actions per episode at most"""
    json: bool = False
    """print the result as JSON"""


def main(args: Args) -> None:
    from agents.backbones import load_backbones
    from agents.baselines import make_baseline
    from agents.bc import load_policy
    from agents.bench import bench_closed_loop
    from agents.pretrain import default_backbones

    if args.episodes < 1 or args.max_steps < 1:
        raise SystemExit(f"--episodes ({args.episodes}) and --max-steps ({args.max_steps}) must be >= 1")
    if args.baseline is not None:
        policy = make_baseline(args.baseline)
    else:
        policy = load_policy(args.checkpoint or DEFAULT_CHECKPOINT, None)
    needs = getattr(policy, "needs_features", True)
    backbones = (load_backbones(args.backbones) if args.backbones else default_backbones()) if needs else None
    out = bench_closed_loop(policy, backbones, split=args.split, preset=args.preset, episodes=args.episodes,
                            max_steps=args.max_steps)
    out["policy"] = getattr(policy, "label", None) or getattr(policy, "arch", "policy")
    if args.json:
        print(json.dumps(out))
        return
    print(f"{out['policy']}: {out['closed_loop_steps_per_s']} steps/s closed loop ({out['steps']} steps, "
          f"{out['episodes']} episodes); raw render {out['raw_render_per_s']} frames/s, encode "
          f"{out['encode_per_s']} frames/s, render + encode {out['render_encode_per_s']}/s: ratio {out['ratio']} "
          f"(target >= 0.8)")
    for k, v in out["timing_s"].items():
        print(f"  {k:10s} {v:8.2f} s  {100 * out['timing_share'][k]:5.1f} %")


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

"""Average the weights of policy checkpoints fine-tuned from one parent (a "model soup", `agents.weight_average`).

    python scripts/average_policies.py --checkpoints runs/a/policy.pt runs/b/policy.pt --out runs/soup/policy.pt
    python scripts/average_policies.py --checkpoints A B --weights 0.7 0.3 --out runs/soup/policy.pt

The result is an ordinary checkpoint (evaluate_policy.py, dagger.py and run_stages.py read it); its `extra`
names the ingredients with their sha256 and weights.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import tyro

from cnav_sapien.cli import run_cli


@dataclass
class Args:
    checkpoints: tuple[Path, ...]
    """two or more checkpoints of one model (same arch, config and backbones)"""
    out: Path
    """where the averaged checkpoint is written (never one of --checkpoints)"""
    weights: tuple[float, ...] | None = None
    """one non-negative weight per checkpoint, summing to 1 (None: uniform)"""


def main(args: Args) -> None:
    from agents.bc import save_policy
    from agents.weight_average import WeightAverageError, average_checkpoints

    if any(args.out.resolve() == p.resolve() for p in args.checkpoints):
        raise WeightAverageError(f"--out {args.out} is one of --checkpoints; write the average elsewhere")
    policy, ingredients = average_checkpoints(args.checkpoints, args.weights)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_policy(args.out, policy, extra={"averaged_from": ingredients})
    print(json.dumps({"out": str(args.out), "arch": policy.arch, "averaged_from": ingredients}, indent=1))


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

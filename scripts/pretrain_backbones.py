"""Pretrain the default RGB and depth backbones on frames of pretraining houses; write assets/backbones/.

    python scripts/pretrain_backbones.py --preset small --frames 14000 --epochs 8
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import tyro

from cnav_sapien.cli import run_cli


@dataclass
class Args:
    preset: str = "small"
    """preset whose pretraining houses (seed range 2000000..) provide the frames"""
    frames: int = 14000
    """labelled frames to render"""
    epochs: int = 8
    """pretraining epochs"""
    seed: int = 0
    """seed of the frame sampling and of the training"""
    out: Path = Path("assets/backbones")
    """where weights.pt and manifest.json go"""
    frames_cache: Path | None = Path("data/pretrain/frames.pt")
    """rendered frames are kept here and reused when present"""
    augment: bool = False
    """random mirror (labels mirrored too) and colour jitter of every training batch (the shipped weights: off)"""
    houses: int | None = None
    """pretraining houses to render from (None: the preset's, small 24)"""
    val_houses: int = 0
    """pretraining houses held out (the last seeds) to report validation losses (the shipped weights: 0)"""
    recolor: float = 0.0
    """probability that an object of the pretraining houses gets random part colours (domain randomisation;
    the shipped weights: 0); a frames cache rendered with another value is re-rendered"""
    threads: int = 1
    """torch threads (1 stays fast when another job holds the second core)"""


def main(args: Args) -> None:
    import torch

    from agents.pretrain import build_default_backbones

    torch.set_num_threads(args.threads)

    summary = build_default_backbones(args.preset, args.frames, args.epochs, args.seed, args.out, args.frames_cache,
                                      augment=args.augment, val_houses=args.val_houses,
                                      houses=args.houses, recolor=args.recolor)
    print(json.dumps({k: v for k, v in summary.items() if k != "visible_rate"}, indent=1))


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

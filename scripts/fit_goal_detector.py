"""Fit the goal detector (`agents.goal_cues`) to frozen backbones on labelled pretraining frames.

    python scripts/fit_goal_detector.py                       # the default assets/backbones_efficientnet
    python scripts/fit_goal_detector.py --backbones assets/backbones   # the small CNNs
    python scripts/fit_goal_detector.py --val-houses 3 --no-save   # held-out metrics only

Writes goal_detector.pt / goal_detector.json beside the backbones' weights; `--goal-cues` in
train_policy.py / run_stages.py reads them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import tyro

from cnav_sapien.cli import run_cli


@dataclass
class Args:
    backbones: Path = Path("assets/backbones_efficientnet")
    """folder of the backbone weights the detector is fitted to (and written beside): the default backbones
    (`agents.pretrain.DEFAULT_BACKBONES_DIR`) unless given"""
    preset: str = "small"
    """preset whose pretraining houses (seed range 2000000..) provide the frames"""
    frames: int = 14000
    """labelled frames (the shipped backbones were pretrained on these 14,000)"""
    frames_cache: Path | None = Path("data/pretrain/frames.pt")
    """rendered frames are kept here and reused when present (shared with pretrain_backbones.py)"""
    epochs: int = 40
    """passes over the frames' cached features"""
    seed: int = 0
    """seed of the frame sampling and of the fit"""
    val_houses: int = 0
    """pretraining houses held out (the last seeds) to report held-out metrics (the shipped detector: 0)"""
    save: bool = True
    """write the detector beside the backbones (--no-save: only print the metrics)"""
    recolor: float = 0.0
    """probability that an object of the pretraining houses gets random part colours (domain randomisation;
    the shipped weights: 0); a frames cache rendered with another value is re-rendered"""
    threads: int = 1
    """torch threads"""


def main(args: Args) -> None:
    import torch

    from agents.pretrain import build_goal_detector

    torch.set_num_threads(args.threads)
    summary = build_goal_detector(args.backbones, preset=args.preset, frames=args.frames, seed=args.seed,
                                  frames_cache=args.frames_cache, val_houses=args.val_houses, epochs=args.epochs,
                                  save=args.save, recolor=args.recolor)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

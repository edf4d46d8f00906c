"""Collect expert demonstrations per stage into torchrl replay buffers (README.md (Expert demonstrations)).

    python scripts/collect_demos.py --split hm3d --preset tiny
    python scripts/collect_demos.py --split mp3d --preset small --stages 1 2 --workers 2 --noise 0.1
"""

from __future__ import annotations

import json
import logging
import sys
from dataclasses import dataclass
from pathlib import Path

import tyro

from cnav_sapien.demos import DEMO_SEED, DemoError, collect_demos


@dataclass
class Args:
    split: str = "hm3d"
    """category split: hm3d or mp3d"""
    preset: str = "tiny"
    """experiment scale: tiny, small or paper"""
    stages: tuple[int, ...] = (1, 2, 3, 4)
    """stages to collect (1 .. 4); complete stages are skipped, partial ones finished"""
    workers: int = 1
    """collector worker processes (one env each); 1 runs the env in this process"""
    out: Path | None = None
    """demos root (None: data/demos, i.e. $CNAV_DATA/demos; data/demos_search for --expert search)"""
    expert: str = "shortest"
    """who acts: shortest (the shortest-path expert) or search (looks for the goal room by room, then walks
    the shortest path to it once it is in view)"""
    noise: float | None = None
    """DART noise: probability of a random movement action instead of the expert's (None: the preset's,
    small 0.2)"""
    seed: int = DEMO_SEED
    """seed of the noise (the default is the one every training run collects with, so runs of any training seed
    share these demonstrations and their cached features)"""
    library: str | None = None
    """furniture library (None: the preset's)"""
    progress: bool = True
    """show the tqdm progress bar"""


def main(args: Args) -> int:
    logging.getLogger("torchrl").setLevel(logging.ERROR)
    try:
        summary = collect_demos(args.split, args.preset, args.stages, args.out, workers=args.workers, seed=args.seed,
                                noise=args.noise, library=args.library, progress=args.progress,
                                expert=args.expert)
    except DemoError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Args)))

"""Write a top-down map and an egocentric RGB-D strip of one generated house.

    python scripts/render_scene.py --seed 1000000
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import tyro

from cnav_sapien.cli import run_cli


@dataclass
class Args:
    seed: int = 1_000_000
    """house seed (train 0.., eval 1000000.., pretrain 2000000..)"""
    preset: str = "tiny"
    """house size preset: tiny, small, paper"""
    split: str = "hm3d"
    """category split whose categories the episode's goal comes from: hm3d or mp3d"""
    frames: int = 6
    """frames in the egocentric strip"""
    image_size: int = 128
    """camera resolution (square)"""
    library: str = "sh3d"
    """furniture library: procedural or sh3d"""
    out: Path = Path("runs/pictures")
    """output folder"""


def main(args: Args) -> None:
    from cnav_sapien.pictures import render_scene_pictures

    paths = render_scene_pictures(args.seed, args.out, preset=args.preset, split=args.split, frames=args.frames,
                                  image_size=args.image_size, library=args.library)
    for name, path in paths.items():
        print(f"{name}: {path}")


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

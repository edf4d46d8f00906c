"""`make demo`: the main job on the tiny preset.

Until the continual pipeline lands this renders one house: its top-down map and an egocentric strip.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import tyro

from cnav_sapien.cli import run_cli


@dataclass
class Args:
    out: Path = Path("runs/demo")
    """output folder"""
    seed: int = 1_000_000
    """house seed of the pictures"""


def main(args: Args) -> None:
    from cnav_sapien.pictures import render_scene_pictures

    for name, path in render_scene_pictures(args.seed, args.out / "pictures").items():
        print(f"{name}: {path}")


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

"""Env steps/s vs the raw SAPIEN render loop of the same scene and camera (target: ratio >= 0.9).

    python scripts/bench_env.py --json
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import tyro

from cnav_sapien.cli import run_cli


@dataclass
class Args:
    image_size: int = 128
    """camera resolution (square)"""
    steps: int = 50
    """steps per timing"""
    repeats: int = 12
    """interleaved env / raw timing pairs; medians are reported"""
    preset: str = "tiny"
    """house preset"""
    library: str = "sh3d"
    """furniture library: procedural or sh3d"""
    json: bool = False
    """print one JSON object instead of a table"""


def main(args: Args) -> None:
    from cnav_sapien.bench import bench_env

    result = bench_env(args.image_size, args.steps, args.preset, args.library, args.repeats)
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:>18}: {v}")


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

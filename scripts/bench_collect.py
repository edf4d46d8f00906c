"""Demonstration collection rate with 1 and 2 workers vs the raw SAPIEN render rate (README.md (Expert demonstrations)).

    python scripts/bench_collect.py --json
"""

from __future__ import annotations

import json
import logging
import sys
from dataclasses import dataclass

import tyro

from cnav_sapien.demos import DemoError
from cnav_sapien.demos.bench import bench_collect


@dataclass
class Args:
    split: str = "hm3d"
    """category split: hm3d or mp3d"""
    preset: str = "tiny"
    """experiment scale whose train episodes are collected"""
    stages: tuple[int, ...] = (1, 2, 3, 4)
    """stages whose episodes are collected"""
    workers: tuple[int, ...] = (1, 2)
    """worker counts to time"""
    library: str | None = None
    """furniture library (None: the preset's)"""
    repeats: int = 2
    """rounds of collections (each followed by a raw render pass)"""
    json: bool = False
    """print only the JSON object"""


def main(args: Args) -> int:
    logging.getLogger("torchrl").setLevel(logging.ERROR)
    try:
        result = bench_collect(args.split, args.preset, args.stages, args.workers, args.library, args.repeats)
    except DemoError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:>32}: {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main(tyro.cli(Args)))

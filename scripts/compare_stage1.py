"""Compare two stage-1 settings on the same episodes: SR difference with a paired 95 % interval and a verdict.

    python scripts/compare_stage1.py --a benchmarks/stage1/X_s0_eval --b benchmarks/stage1/Y_s0_eval
    python scripts/compare_stage1.py --a benchmarks/stage1/X_s0_eval benchmarks/stage1/X_s1_eval \
        --b benchmarks/stage1/Y_s0_eval benchmarks/stage1/Y_s1_eval --json

    python scripts/compare_stage1.py --a benchmarks/stage1/X_s0_eval benchmarks/stage1_draws/X_s0_eval_d1 \
        benchmarks/stage1/X_s1_eval benchmarks/stage1_draws/X_s1_eval_d1 --b ...

A setting is one committed record (one training seed) or several (their mean over seeds); records of one
training seed with different `decoding_seed`s are decoding draws of that policy, averaged per episode first.
Every record must hold the same episodes (`continual.stage1_compare`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import tyro

from cnav_sapien.cli import run_cli


@dataclass
class Args:
    a: tuple[Path, ...]
    """record folders of setting A (benchmarks/stage1/<name>; one per training seed, or one per decoding draw)"""
    b: tuple[Path, ...]
    """record folders of setting B"""
    json: bool = False
    """print the comparison as JSON"""


def main(args: Args) -> None:
    from continual.stage1_compare import compare_settings, format_comparison, read_record

    comparison = compare_settings([read_record(p) for p in args.a], [read_record(p) for p in args.b])
    print(json.dumps(comparison, indent=1) if args.json else format_comparison(comparison))


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

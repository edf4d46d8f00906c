"""`make demo`: the whole pipeline on the tiny preset, then the results table.

Renders one house (top-down map and egocentric frames), collects expert demonstrations of the four hm3d
stages with torchrl, trains the LLM-decoder policy with C-Nav stage by stage, evaluates it after every
stage in unseen houses on all categories seen so far, and writes results.json and report.md.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import tyro

from cnav_sapien.cli import run_cli


@dataclass
class Args:
    arch: str = "llm"
    """decoder: rnn, transformer, bev, llm"""
    method: str = "cnav"
    """continual method"""
    out: Path = Path("runs/demo")
    """output folder"""
    seed: int = 0
    """seed of the run"""
    pictures_seed: int = 1_000_000
    """house seed of the pictures"""


def main(args: Args) -> None:
    from cnav_sapien.pictures import render_scene_pictures
    from continual.runner import RunConfig, RunError, run_stages
    from continual.tables import format_results_table

    for name, path in render_scene_pictures(args.pictures_seed, args.out / "pictures").items():
        print(f"{name}: {path}")
    cfg = RunConfig(arch=args.arch, method=args.method, preset="tiny", seed=args.seed, out=str(args.out))
    try:
        results = run_stages(cfg)
    except RunError as e:  # a demo folder of older code or weights: keep it aside, run afresh
        run_dir = args.out / cfg.name()
        kept = run_dir.with_name(f"{run_dir.name}.stale-{time.strftime('%Y%m%d-%H%M%S')}")
        print(f"{e}\nmoving it to {kept} and starting a fresh demo run")
        run_dir.rename(kept)
        results = run_stages(cfg)
    print(format_results_table(results))
    print(f"report: {args.out / cfg.name() / 'report.md'}")


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

"""Evaluate a policy checkpoint or a baseline in unseen (eval-range) houses; print per-category SR / SPL.

    python scripts/evaluate_policy.py --checkpoint runs/x/stage_1.pt --split hm3d --preset tiny --stages 1
    python scripts/evaluate_policy.py --baseline random --split hm3d --preset tiny --stages 1 --json
    python scripts/evaluate_policy.py --ensemble runs/a/policy.pt runs/b/policy.pt --preset small --stages 1
    python scripts/evaluate_policy.py --baseline frontier --split hm3d --preset small --stages 1 2 3 4 \
        --pointcloud-dir runs/frontier_maps
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import tyro

from agents.config import DecodingOptions
from cnav_sapien.cli import run_cli


@dataclass
class Args(DecodingOptions):
    checkpoint: Path | None = None
    """policy checkpoint written by agents.bc.save_policy (give this, --ensemble or --baseline)"""
    ensemble: tuple[Path, ...] = ()
    """two or more checkpoints acting as one policy: at every step the mean of their action probabilities
    (`agents.ensemble`; same arch, config, backbones and goal detector)"""
    ensemble_combine: str = "mixture"
    """--ensemble: mixture (mean of the members' probabilities) or product (mean of their log-probabilities,
    renormalised: an action needs every member's weight)"""
    baseline: str | None = None
    """a policy without learning: random, forward, expert (the shortest-path oracle) or frontier (the zero-shot
    map agent: frontier exploration on its own open3d map + the goal detector beside --backbones)"""
    arch: str | None = None
    """refuse a checkpoint of another arch (rnn, transformer, bev, llm)"""
    backbones: Path | None = None
    """frozen backbone folder (manifest.json + weights); None: assets/backbones_efficientnet (the small CNNs:
    assets/backbones)"""
    split: str = "hm3d"
    """category split: hm3d or mp3d"""
    preset: str = "tiny"
    """tiny, small or paper"""
    stages: tuple[int, ...] = (1,)
    """stages whose eval episodes are played"""
    categories: tuple[str, ...] | None = None
    """only these goal categories (None: all of --stages)"""
    workers: int = 1
    """worker processes (results equal those of one worker)"""
    batch_envs: int = 4
    """episodes run in lockstep per process"""
    max_steps: int = 500
    """actions per episode at most"""
    episodes_limit: int | None = None
    """at most this many episodes per category"""
    house_range: str = "eval"
    """eval (unseen houses: the benchmark), val (unseen houses with the train furniture models: for choosing
    settings), val_unseen (unseen houses with the eval houses' furniture models: for choosing settings that
    depend on recognising unseen models) or train (the demonstration episodes: a check of fitting)"""
    image_size: int | None = None
    """camera resolution (None: the preset's)"""
    library: str | None = None
    """furniture library (None: the preset's)"""
    seed: int = 0
    """seed of stochastic policies (baselines) and of --decoding sample (one generator per episode)"""
    stop_prob: float = 0.02
    """random baseline: probability of stop at each step"""
    stop_after: int | None = None
    """forward baseline: call stop after this many actions (None: never)"""
    frontier_scoring: str = "detector"
    """frontier baseline: choose frontiers by path length less the detector's value there (detector) or by
    path length alone (nearest)"""
    frontier_detector: bool = True
    """frontier baseline: use the goal detector (off: explore only, never stop on a goal)"""
    pointcloud_dir: Path | None = None
    """frontier baseline: write each episode's fused map as <episode_id>.ply and a top-down <episode_id>.png"""
    video_dir: Path | None = None
    """write <episode_id>.mp4 (RGB | depth) here"""
    topdown_dir: Path | None = None
    """write <episode_id>.png (top-down path) here"""
    out: Path | None = None
    """write the result JSON here"""
    json: bool = False
    """print the result JSON instead of the table"""
    progress: bool = True
    """show a progress bar"""


def main(args: Args) -> None:
    from agents.evaluation import format_table, run_evaluation

    baseline_kwargs = {"random": {"seed": args.seed, "stop_prob": args.stop_prob},
                       "forward": {"seed": args.seed, "stop_after": args.stop_after},
                       "frontier": {"backbones_dir": None if args.backbones is None else str(args.backbones),
                                    "scoring": args.frontier_scoring, "detector": args.frontier_detector,
                                    "pointcloud_dir": None if args.pointcloud_dir is None
                                    else str(args.pointcloud_dir)},
                       }.get(args.baseline or "", {})
    if args.pointcloud_dir is not None and args.baseline != "frontier":
        raise SystemExit("--pointcloud-dir is for --baseline frontier (the map agent)")
    result = run_evaluation(
        checkpoint=args.checkpoint, ensemble=args.ensemble, ensemble_combine=args.ensemble_combine,
        baseline=args.baseline, arch=args.arch,
        backbones_dir=args.backbones, baseline_kwargs=baseline_kwargs, out=args.out, split=args.split,
        preset=args.preset, stages=args.stages,
        categories=args.categories, workers=args.workers, batch_envs=args.batch_envs, max_steps=args.max_steps,
        episodes_limit=args.episodes_limit, house_range=args.house_range, image_size=args.image_size,
        library=args.library, seed=args.seed, decoding_options=args.decoding_options(), video_dir=args.video_dir,
        topdown_dir=args.topdown_dir,
        progress=args.progress and not args.json)
    print(json.dumps(result.to_json()) if args.json else format_table(result))


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

"""Single-stage training: behaviour-clone one architecture on one stage's demonstrations and evaluate it in
unseen houses, beside the random and forward-until-blocked baselines (`scripts/train_policy.py`). No continual
learning: the stage-1 numbers every continual method starts from.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch

from cnav_sapien.demos import load_stage
from cnav_sapien.fileio import atomic_write_bytes
from cnav_sapien.presets import get_preset
from cnav_sapien.splits import check_split, stage_categories

from .baselines import ForwardUntilBlockedPolicy, RandomPolicy
from .bc import save_policy, teacher_forced_metrics, train_bc
from .config import BcOptions, DataOptions, DecodingOptions, EvalOptions, TrainOptions
from .evaluation import evaluate_policy
from .evaluation.episodes import UNSEEN_HOUSE_RANGES
from .feature_cache import backbone_id
from .registry import check_arch
from .stage_data import FeatureStageData
from .training import (
    StageDataConfig,
    TrainingError,
    bc_batch_size,
    check_training_options,
    goal_detector_for,
    learning_rate,
    load_backbones_for,
    new_policy,
    stage_data_config,
    stage_features,
    train_steps,
)

FORWARD_STOP_AFTER = 50  # the forward-until-blocked baseline calls stop after this many actions


@dataclass
class _SingleStageCore:
    arch: str = "transformer"
    """decoder: rnn, transformer, bev, llm"""
    stage: int = 1
    """stage whose categories are trained and evaluated (1-4)"""
    seed: int = 0
    """seed of training and evaluation"""
    out: str = "runs"
    """where the policy and summary.json go (<out>/single__<arch>__<split>__stage<k>__<preset>__<seed>)"""


@dataclass
class SingleStageConfig(DecodingOptions, EvalOptions, BcOptions, TrainOptions, DataOptions, _SingleStageCore):
    """Train one architecture on one stage and evaluate it (no continual learning). Decoding applies to the
    trained policy; the baselines act their own way."""

    eval_house_range: str = "eval"
    """eval (unseen houses: the benchmark), val (unseen houses, train furniture: for choosing settings) or
    val_unseen (unseen houses with the eval houses' furniture models: for choosing settings)"""
    baselines: bool = True
    """also evaluate the random and forward-until-blocked baselines"""
    holdout_houses: int = 0
    """hold the demonstrations of this many train houses out of training; their teacher-forced BC loss is
    measured every --validate-every steps and the weights with the lowest one are kept (0: off, the paper's)"""
    validate_every: int | None = None
    """steps between the held-out checks (None: once per epoch)"""


def holdout_split(cfg: StageDataConfig, stage: int, data: FeatureStageData, houses: int
                  ) -> tuple[FeatureStageData, FeatureStageData, list[int]]:
    """The stage's trajectories split by house: those of the last `houses` train houses (by seed) held out,
    the rest for training. Why by house: a held-out trajectory from a trained-on house would reward memorising
    the house. Returns (train, held_out, held-out house seeds)."""
    demos = load_stage(cfg.split, cfg.preset, stage, noise=cfg.demo_noise, expert=cfg.demo_expert)
    house_of = demos.trajectory_houses()
    seeds = sorted(set(house_of.values()))
    if not 0 < houses < len(seeds):
        raise TrainingError(f"holdout_houses must be between 1 and {len(seeds) - 1} (the stage has {len(seeds)} "
                       f"train houses), got {houses}")
    held = set(seeds[-houses:])
    held_ids = [t for t, h in house_of.items() if h in held]
    train_ids = [t for t, h in house_of.items() if h not in held]
    return data.subset(train_ids), data.subset(held_ids), sorted(held)


def train_single_stage(cfg: SingleStageConfig, *, progress: bool = True) -> dict:
    """Behaviour-clone `cfg.arch` on stage `cfg.stage`, evaluate in unseen houses (and the baselines)."""
    check_arch(cfg.arch)
    check_split(cfg.split)
    preset = get_preset(cfg.preset)
    if cfg.eval_house_range not in UNSEEN_HOUSE_RANGES:
        raise TrainingError(f"eval_house_range must be one of {', '.join(UNSEEN_HOUSE_RANGES)} "
                            f"(got {cfg.eval_house_range!r})")
    check_training_options(cfg)
    if not 0 <= cfg.holdout_houses < preset.train_houses:  # before any work; holdout_split checks the demos
        raise TrainingError(f"holdout_houses must be between 1 and {preset.train_houses - 1} (0: off), "
                       f"got {cfg.holdout_houses}")
    categories = list(stage_categories(cfg.split, cfg.stage))
    torch.set_num_threads(cfg.torch_threads)
    run_cfg = stage_data_config(cfg)
    torch.manual_seed(cfg.seed)
    backbones = load_backbones_for(run_cfg)
    detector = goal_detector_for(cfg)
    data = stage_features(run_cfg, cfg.stage, backbones)
    batch_size = bc_batch_size(cfg)
    held_out_houses: list[int] = []
    validate = None
    if cfg.holdout_houses:
        data, held_out, held_out_houses = holdout_split(run_cfg, cfg.stage, data, cfg.holdout_houses)
        validate = lambda p: teacher_forced_metrics(p, held_out.batches(batch_size))["bc_loss"]  # noqa: E731
    policy = new_policy(cfg.arch, backbones, cfg.policy_overrides, detector)
    epoch_batches = len(data.batches(batch_size))
    steps = train_steps(cfg, epoch_batches)
    lr = learning_rate(cfg)
    log = train_bc(policy, lambda: data.batches(batch_size), steps=steps, lr=lr, progress=progress,
                   validate=validate, validate_every=cfg.validate_every or epoch_batches)
    policy.eval()
    out_dir = Path(cfg.out) / f"single__{cfg.arch}__{cfg.split}__stage{cfg.stage}__{cfg.preset}__{cfg.seed}"
    out_dir.mkdir(parents=True, exist_ok=True)
    save_policy(out_dir / "policy.pt", policy, backbones_id=backbone_id(backbones))
    kwargs = dict(split=cfg.split, preset=cfg.preset, categories=categories, workers=cfg.eval_workers,
                  max_steps=cfg.eval_max_steps or preset.eval_max_steps,
                  seed=cfg.seed, library=cfg.library, episodes_limit=cfg.eval_episodes_per_category,
                  progress=progress, house_range=cfg.eval_house_range)
    rows = {cfg.arch: evaluate_policy(policy, backbones, decoding_options=cfg.decoding_options(), **kwargs)}
    if cfg.baselines:
        rows["random"] = evaluate_policy(RandomPolicy(seed=cfg.seed), backbones, **kwargs)
        rows["forward"] = evaluate_policy(ForwardUntilBlockedPolicy(seed=cfg.seed, stop_after=FORWARD_STOP_AFTER),
                                          backbones, **kwargs)
    summary = {"arch": cfg.arch, "split": cfg.split, "stage": cfg.stage, "preset": cfg.preset, "seed": cfg.seed,
               "demo_noise": run_cfg.demo_noise, "demo_expert": cfg.demo_expert, "random_start": cfg.random_start,
               "length_buckets": cfg.length_buckets,
               "policy_overrides": cfg.policy_overrides, "eval_house_range": cfg.eval_house_range,
               **cfg.decoding_kwargs(),
               "train_steps": log["steps"], "train_seconds": round(log["seconds"], 1),
               "train_final": {k: v for k, v in log["final"].items() if k != "lr"},  # bc_loss, progress_loss ...
               "train_final_mean": log["final_mean"],  # the same over the last steps: less noisy
               "train_frames": data.frames(), "trajectories": len(data),
               "results": {name: r.to_json() for name, r in rows.items()}}
    if validate is not None:
        summary.update(holdout_houses=held_out_houses, validation=log["validation"], best_step=log["best_step"],
                       best_val_loss=log["best_val_loss"])
    atomic_write_bytes(out_dir / "summary.json", (json.dumps(summary, indent=1) + "\n").encode())
    return summary

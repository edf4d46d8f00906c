"""What training a policy on one stage's demonstrations needs, shared by the stage runner
(`continual.runner`), single-stage training (`agents.single_stage`) and DAgger (`agents.dagger`): the
demonstrations (collected if missing, encoded once by the frozen backbones, cached), the backbones and goal
detector of a configuration, a fresh policy, the learning rate and step budget, and the checks of the options
they share.

The functions take any configuration with the fields they read (`continual.runner.RunConfig`,
`agents.single_stage.SingleStageConfig`, or a `StageDataConfig` built for the purpose).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from cnav_sapien.assets import data_root
from cnav_sapien.expert import EXPERTS
from cnav_sapien.fileio import directory_lock
from cnav_sapien.presets import get_preset

from .evaluation.rollout import check_decoding
from .hyperparams import PAPER, training_schedule
from .policy import PolicyConfig
from .registry import make_policy
from .stage_data import FeatureStageData


class TrainingError(ValueError):
    """A bad training option (noise, random start, decoding, expert ...); one line naming the value."""


@dataclass
class StageDataConfig:
    """Which demonstrations a stage trains on, encoded by which backbones, batched how (what `stage_features`,
    `load_backbones_for` and `learning_rate` read)."""

    arch: str
    split: str = "hm3d"
    preset: str = "tiny"
    seed: int = 0
    collect_workers: int = 1
    demo_noise: float = 0.0  # DART noise of the demonstrations (resolve_demo_noise: the preset's unless given)
    demo_expert: str = "shortest"
    library: str | None = None
    backbones: str | None = None  # a backbone weights folder; None: the shipped default
    random_start: float = 0.0
    length_buckets: int = 0
    lr: float | None = None


def stage_data_config(cfg, arch: str | None = None) -> StageDataConfig:
    """The `StageDataConfig` of a configuration built of `agents.config`'s groups (single-stage training,
    DAgger): its data and training options, the preset's DART noise unless given; `arch` where the policy
    decides it (DAgger's checkpoint)."""
    return StageDataConfig(arch=arch or cfg.arch, split=cfg.split, preset=cfg.preset, seed=cfg.seed,
                           collect_workers=cfg.collect_workers,
                           demo_noise=resolve_demo_noise(cfg.demo_noise, get_preset(cfg.preset)),
                           demo_expert=cfg.demo_expert, library=cfg.library, backbones=cfg.backbones,
                           random_start=getattr(cfg, "random_start", 0.0), length_buckets=cfg.length_buckets,
                           lr=cfg.lr)


def resolve_demo_noise(noise: float | None, preset) -> float:
    """The run's DART noise: the preset's unless given; in [0, 1)."""
    noise = preset.demo_noise if noise is None else float(noise)
    if not 0.0 <= noise < 1.0:
        raise TrainingError(f"demo_noise must be in [0, 1) (got {noise})")
    return noise


def check_random_start(probability: float) -> None:
    """One line for a random-start probability outside [0, 1] (before any data is loaded)."""
    if not 0.0 <= probability <= 1.0:
        raise TrainingError(f"random_start must be in [0, 1] (got {probability})")


def check_training_options(cfg) -> None:
    """The options a stage run and a single-stage run share: random start, decoding, policy overrides.

    Checked before any work so that a bad value is one line, not a failure after collection or training.
    """
    check_random_start(cfg.random_start)
    check_decoding(cfg.decoding_options())
    if cfg.uses_detector and not cfg.policy_overrides.get("goal_cues"):
        raise TrainingError("a stop gate needs a policy with goal cues (--goal-cues): its goal detector decides")
    if not isinstance(cfg.length_buckets, int) or cfg.length_buckets < 0:
        raise TrainingError(f"length_buckets must be an integer >= 0 (got {cfg.length_buckets!r})")
    if cfg.demo_expert not in EXPERTS:
        raise TrainingError(f"unknown demo_expert {cfg.demo_expert!r} (expected one of: {', '.join(EXPERTS)})")
    PolicyConfig.from_dict(cfg.policy_overrides)  # unknown keys or bad values


def backbones_dir(cfg) -> Path:
    from agents.pretrain import DEFAULT_BACKBONES_DIR

    return Path(cfg.backbones) if cfg.backbones else DEFAULT_BACKBONES_DIR


def load_backbones_for(cfg):
    from agents.backbones import load_backbones

    return load_backbones(backbones_dir(cfg))


def goal_detector_for(cfg) -> dict | None:
    """The goal detector fitted to the run's backbones when its policy has goal cues (checked before any data
    is collected or encoded, so a missing detector is one line up front), else None."""
    from agents.goal_cues import load_goal_detector

    return load_goal_detector(backbones_dir(cfg)) if cfg.policy_overrides.get("goal_cues") else None


def new_policy(arch: str, backbones, overrides: dict, detector: dict | None):
    """A freshly initialised policy for features of `backbones`, its goal detector filled when it has one."""
    policy = make_policy(arch, PolicyConfig(rgb_dim=backbones.rgb_dim, depth_dim=backbones.depth_dim, **overrides))
    if detector is not None:
        policy.encoder.goal_detector.load_heads(detector)
    return policy


def feature_cache_dir(cfg, stage: int, backbones_id: str) -> Path:
    """`data/features/<split>/<preset>[-<expert>]/<backbones id>/stage_<k>`: the stage's encoded demonstrations."""
    preset_dir = cfg.preset if cfg.demo_expert == "shortest" else f"{cfg.preset}-{cfg.demo_expert}"
    return data_root() / "features" / cfg.split / preset_dir / backbones_id / f"stage_{stage}"


def stage_features(cfg, stage: int, backbones) -> FeatureStageData:
    """Demonstrations of `stage` (collected if missing, with `DEMO_SEED` whatever the run's training seed)
    encoded by `backbones` (cached)."""
    from agents.feature_cache import FeatureCache, backbone_id, build_feature_cache
    from cnav_sapien.demos import DEMO_SEED, DemoError, collect_stage, load_stage

    demo_args = dict(noise=cfg.demo_noise, expert=cfg.demo_expert)
    try:
        demos = load_stage(cfg.split, cfg.preset, stage, **demo_args)
    except FileNotFoundError:
        try:
            collect_stage(cfg.split, cfg.preset, stage, workers=cfg.collect_workers, seed=DEMO_SEED, **demo_args)
        except DemoError as error:  # the folder holds the stage collected with other arguments (another seed, by
            try:  # hand or by an older run, while this one waited for its lock): use it, as a run started later does
                demos = load_stage(cfg.split, cfg.preset, stage, **demo_args)
            except FileNotFoundError:  # not that: the collection's own error (e.g. no disk room for the merge)
                raise error from None
        else:
            demos = load_stage(cfg.split, cfg.preset, stage, **demo_args)
    cache_dir = feature_cache_dir(cfg, stage, backbone_id(backbones))
    source = {"demos": demos.manifest_digest()} if hasattr(demos, "manifest_digest") else {}
    # one encoder per backbone folder at a time: a second run (another method on the same stage) waits, then
    # loads the cache the first one built instead of encoding the same frames again
    folder = cache_dir.parent
    with directory_lock(folder, waiting=f"waiting for another process encoding features in {folder}"):
        cache = None
        if (cache_dir / "index.json").exists():
            cache = FeatureCache(cache_dir)
            if cache.meta.get("source") != source:
                cache = None
        if cache is None:
            build_feature_cache(demos.iter_trajectories(), backbones, cache_dir, source=source,
                                total=demos.num_trajectories() if hasattr(demos, "num_trajectories") else None)
            cache = FeatureCache(cache_dir)
    return FeatureStageData(cache, with_bev=cfg.arch == "bev", seed=cfg.seed + stage, random_start=cfg.random_start,
                            length_buckets=cfg.length_buckets)


def train_steps(cfg, epoch_batches: int) -> int:
    """Optimiser steps of one stage: epochs x batches per epoch, capped by the run's or the preset's cap
    (`cfg.epochs` / `cfg.max_train_steps`, else the preset's `TrainingSchedule`)."""
    schedule = training_schedule(cfg.preset)
    steps = (cfg.epochs or schedule.epochs) * epoch_batches
    cap = cfg.max_train_steps if cfg.max_train_steps is not None else schedule.max_train_steps
    return max(1, min(steps, cap) if cap is not None else steps)


def bc_batch_size(cfg) -> int:
    """Trajectories per BC batch: the run's, else the preset's schedule's (the paper's 32 for small)."""
    return cfg.batch_size or training_schedule(cfg.preset).batch_size


def learning_rate(cfg) -> float:
    """The run's lr, else the paper's (1e-4 for the LLM decoder, 3e-4 otherwise)."""
    return cfg.lr if cfg.lr is not None else (PAPER.lr_llm if cfg.arch == "llm" else PAPER.lr)

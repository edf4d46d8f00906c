"""Continual-learning strategies: one class per method behind the `Strategy` hooks, and their registry.

| method   | class              | what it does between / during stages                                      |
|----------|--------------------|---------------------------------------------------------------------------|
| finetune | FinetuneStrategy   | nothing (lower bound)                                                     |
| lora     | LoRAStrategy       | adapters on the linear layers from stage 1 on, folded after each stage    |
| lwf      | LwFStrategy        | 0.2 * KL(previous-stage logits || current logits) on current data         |
| merge    | MergeStrategy      | after stages >= 1: weights = 0.7 current + 0.3 previous                   |
| replay   | ReplayStrategy     | p raw trajectories per category, mixed into later stages' batches         |
| cnav     | CNavStrategy       | L_curr + 5 L_KD (encoder features) + 5 L_FR (LOF keyframe feature buffer) |
| joint    | JointStrategy      | every stage trains on all stages' data so far (upper bound)               |

Ablations (cnav only): no_kd, no_fr, full / uniform / lof / cluster (keyframe sampling), frozen_encoder;
the retention ratio is the `retention` option.

Examples:
    >>> from continual.strategies import make_strategy
    >>> make_strategy("cnav", ablations=("no_kd", "uniform"), per_category=4).ablations
    ('no_kd', 'uniform')
    >>> make_strategy("cnav", ablations="uniform,cluster")
    Traceback (most recent call last):
    ...
    continual.strategies.base.StrategyError: conflicting ablations 'uniform' and 'cluster' (both set sampling)
"""

from __future__ import annotations

import inspect
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from agents.registry import check_arch

from .base import (
    CumulativeStageData,
    InMemoryStageData,
    MixedBatches,
    StageData,
    Strategy,
    StrategyError,
    TrajectoryBatches,
    collate_trajectories,
    read_summary,
    sample_per_category,
)
from .cnav import (
    KD_DISTANCE_BY_SPLIT,
    KD_DISTANCES,
    SAMPLINGS,
    CNavStrategy,
    feature_distillation_loss,
    feature_replay_loss,
    kd_distance_for_split,
)
from .finetune import FinetuneStrategy
from .joint import JointStrategy
from .lora import LORA_ARCHS, LoRAStrategy, check_lora_arch, lora_targets
from .lwf import LwFStrategy, lwf_kl
from .merge import MergeStrategy, merge_state_dicts
from .replay import ReplayStrategy

STRATEGIES: dict[str, type[Strategy]] = {
    cls.name: cls for cls in (FinetuneStrategy, LoRAStrategy, LwFStrategy, MergeStrategy, ReplayStrategy,
                              CNavStrategy, JointStrategy)
}
METHODS: tuple[str, ...] = tuple(STRATEGIES)
ABLATION_OPTIONS: dict[str, dict[str, Any]] = {
    "no_kd": {"kd": False},
    "no_fr": {"fr": False},
    **{sampling: {"sampling": sampling} for sampling in SAMPLINGS},
    "frozen_encoder": {"frozen_encoder": True},
}
ABLATIONS: tuple[str, ...] = tuple(ABLATION_OPTIONS)

__all__ = [
    "ABLATIONS", "ABLATION_OPTIONS", "KD_DISTANCES", "KD_DISTANCE_BY_SPLIT", "LORA_ARCHS", "METHODS", "SAMPLINGS",
    "STRATEGIES", "CNavStrategy", "CumulativeStageData", "FinetuneStrategy", "InMemoryStageData", "JointStrategy",
    "LoRAStrategy", "LwFStrategy", "MergeStrategy", "MixedBatches", "ReplayStrategy", "StageData", "Strategy",
    "StrategyError", "TrajectoryBatches", "check_lora_arch", "collate_trajectories", "feature_distillation_loss",
    "feature_replay_loss", "kd_distance_for_split", "load_strategy", "lora_targets", "lwf_kl", "make_strategy",
    "merge_state_dicts", "option_names", "parse_ablations", "read_summary", "sample_per_category",
]


def option_names(method: str) -> tuple[str, ...]:
    """The keyword options `make_strategy(method, ...)` accepts."""
    params = inspect.signature(_strategy_class(method).__init__).parameters
    return tuple(name for name, p in params.items() if p.kind is p.KEYWORD_ONLY)


def _strategy_class(method: str) -> type[Strategy]:
    if method not in STRATEGIES:
        raise StrategyError(f"unknown method {method!r} (expected one of: {', '.join(METHODS)})")
    return STRATEGIES[method]


def parse_ablations(ablations: str | Iterable[str]) -> tuple[str, ...]:
    """Ablation names from a tuple or a comma-separated string ("no_kd,uniform"), checked, in order."""
    names = [a.strip() for a in ablations.split(",")] if isinstance(ablations, str) else list(ablations)
    names = [a for a in names if a]
    for name in names:
        if name not in ABLATION_OPTIONS:
            raise StrategyError(f"unknown ablation {name!r} (expected one of: {', '.join(ABLATIONS)})")
    return tuple(dict.fromkeys(names))


def make_strategy(method: str, *, ablations: str | Iterable[str] = (), arch: str | None = None,
                  **options: Any) -> Strategy:
    """The strategy of `method` (one of METHODS) with `options` (its constructor's keyword arguments).

    `ablations` (cnav only) are names from ABLATIONS, turned into cnav options (`no_kd` -> `kd=False`, ...);
    an ablation and an explicit option that disagree, or two sampling ablations, are refused. With `arch`,
    a method that cannot handle the arch is refused here rather than at the first stage (lora + rnn).
    """
    cls = _strategy_class(method)
    names = parse_ablations(ablations)
    if names and method != "cnav":
        raise StrategyError(f"ablations are only valid for method 'cnav', got method {method!r} with "
                            f"ablations {', '.join(names)}")
    allowed = option_names(method)
    for key in options:
        if key not in allowed:
            raise StrategyError(f"unknown option {key!r} for method {method!r} "
                                f"(expected some of: {', '.join(allowed)})")
    from_ablations: dict[str, tuple[str, Any]] = {}
    for name in names:
        for key, value in ABLATION_OPTIONS[name].items():
            if key in from_ablations and from_ablations[key][1] != value:
                raise StrategyError(f"conflicting ablations {from_ablations[key][0]!r} and {name!r} (both set {key})")
            from_ablations[key] = (name, value)
            if key in options and options[key] != value:
                raise StrategyError(f"ablation {name!r} conflicts with option {key}={options[key]!r}")
    if arch is not None:
        check_arch(arch)
        if method == "lora":
            check_lora_arch(arch)
    kwargs = {**options, **{key: value for key, (_, value) in from_ablations.items()}}
    return cls(**kwargs)


def load_strategy(directory: str | Path, **overrides: Any) -> Strategy:
    """Rebuild the strategy `Strategy.save` wrote to `directory` (method and options from its
    `strategy.json`) and load its state; `overrides` replace options that may change on resume
    (`scratch_dir`)."""
    summary = read_summary(directory)
    strategy = make_strategy(summary["method"], **{**summary["options"], **overrides})
    strategy.load(directory)
    return strategy

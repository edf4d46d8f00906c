"""Evaluation records: one `EpisodeRecord` per episode, an `EvalResult` per evaluation, the per-category
aggregation (the paper's: first over a category's episodes, then over categories), how episodes ended, and
the plain-text table."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np


class EvaluationError(ValueError):
    """Bad evaluation arguments (category not in the split, policy / backbone mismatch, ...)."""


@dataclass
class EpisodeRecord:
    """The outcome of one evaluation episode (metrics as the env reports them after the last action)."""

    episode_id: str
    category: str
    house_seed: int
    success: bool
    spl: float
    soft_spl: float
    steps: int
    distance_to_goal: float | None
    """geodesic metres to the goal region at the end (None where unreachable)"""
    geodesic_distance: float
    path_length: float
    called_stop: bool
    stop_prob: float | None = None
    """softmax probability of `stop` (temperature 1) at the last action: how sure the policy was when it
    stopped or timed out (None in records written before it was kept)"""
    goal_visible: float | None = None
    """the policy's goal detector (goal cues) at the last action: p(the goal category is in view); None for
    policies without one. Why: whether false stops happen where the detector sees no goal"""
    goal_distance: float | None = None
    """likewise its estimated distance to the goal (metres, clipped to 10)"""
    approach_steps: int = 0
    """forward steps of the approach that replaced the policy's stop (evaluation's `stop_approach`; 0: none)"""
    walk_steps: int = 0
    """actions of the walk on the agent's map that replaced the policy's stop (evaluation's `stop_walk`; 0: none)"""

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class EvalResult:
    """Per-episode records and per-category / overall SR, SPL, SoftSPL (percent); `to_json()` is plain JSON.

    `per_category[c]` = {"sr", "spl", "soft_spl", "episodes", "per_episode"}: the shape `continual.results.
    StageResult.from_eval` takes. `sr` / `spl` / `soft_spl` are means over categories.
    """

    policy: str
    split: str
    preset: str
    stages: list[int]
    categories: list[str]
    max_steps: int
    seed: int
    image_size: int
    workers: int
    batch_envs: int
    episodes: list[EpisodeRecord]
    per_category: dict[str, dict[str, Any]]
    sr: float
    spl: float
    soft_spl: float
    seconds: float
    steps: int
    videos: list[str] = field(default_factory=list)
    topdowns: list[str] = field(default_factory=list)
    house_range: str = "eval"
    decoding: str = "greedy"
    temperature: float = 1.0
    stop_threshold: float = 0.0
    stop_gate: float = 0.0
    stop_distance: float = 0.0
    stop_approach: float = 0.0
    stop_walk: float = 0.0
    timing_s: dict[str, float] = field(default_factory=dict)
    """where the evaluation's time went: worker-seconds per phase (`rollout.TIMING_PHASES`, "other" (Python
    between them), "total") and "steps"; empty in results written before it was recorded"""

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["episodes"] = [e.to_json() for e in self.episodes]
        d["steps_per_s"] = self.steps / self.seconds if self.seconds > 0 else None
        return d

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> EvalResult:
        d = dict(d)
        d.pop("steps_per_s", None)
        d["episodes"] = [EpisodeRecord(**e) for e in d["episodes"]]
        return cls(**d)


def aggregate(records: Sequence[EpisodeRecord], categories: Sequence[str]) -> tuple[dict, float, float, float]:
    """Per-category {"sr", "spl", "soft_spl", "episodes", "per_episode"} (percent; `per_episode` the episode
    ids, successes and SPL fractions that `continual.results.EpisodeOutcomes` keeps for the 95 % intervals) and
    the means over categories that have episodes: (per_category, sr, spl, soft_spl)."""
    per_category: dict[str, dict[str, Any]] = {}
    for category in categories:
        rows = [r for r in records if r.category == category]
        if not rows:
            continue
        per_category[category] = {
            "sr": 100.0 * float(np.mean([r.success for r in rows])),
            "spl": 100.0 * float(np.mean([r.spl for r in rows])),
            "soft_spl": 100.0 * float(np.mean([r.soft_spl for r in rows])),
            "episodes": len(rows),
            "per_episode": {"episode_id": [r.episode_id for r in rows], "success": [int(r.success) for r in rows],
                            "spl": [round(float(r.spl), 4) for r in rows]},
        }
    if not per_category:
        return per_category, 0.0, 0.0, 0.0
    means = [float(np.mean([m[k] for m in per_category.values()])) for k in ("sr", "spl", "soft_spl")]
    return per_category, means[0], means[1], means[2]


NEAR_MISS_M = 0.5  # a false stop this close to the goal region counts as a near miss


def outcome_counts(records: Sequence[EpisodeRecord]) -> dict[str, Any]:
    """How the episodes ended: successes, false stops (`stop` called away from the goal) and time-outs (never
    stopped), with the false stops' mean geodesic distance to the goal and median step count, and the *near
    misses*: false stops less than NEAR_MISS_M outside the goal region. Why: SR alone does not say whether a
    policy wanders, gives up early or stops just short, which need different fixes."""
    false_stops = [r for r in records if r.called_stop and not r.success]
    distances = [r.distance_to_goal for r in false_stops if r.distance_to_goal is not None]
    return {"episodes": len(records), "success": sum(r.success for r in records), "false_stop": len(false_stops),
            "near_miss": sum(d < NEAR_MISS_M for d in distances),
            "timeout": sum(not r.called_stop and not r.success for r in records),
            "false_stop_mean_distance_m": float(np.mean(distances)) if distances else None,
            "false_stop_median_steps": float(np.median([r.steps for r in false_stops])) if false_stops else None}


def format_outcomes(counts: Mapping[str, Any]) -> str:
    """One line of `outcome_counts`: "outcomes: 14 success, 32 false stops (4.9 m from the goal, ...), 29 ..."."""
    text = f"outcomes: {counts['success']} success, {counts['false_stop']} false stops"
    if counts["false_stop"]:
        where = (f"{counts['false_stop_mean_distance_m']:.1f} m from the goal on average, "
                 if counts["false_stop_mean_distance_m"] is not None else "")
        text += (f" ({where}median {counts['false_stop_median_steps']:.0f} steps; "
                 f"{counts.get('near_miss', 0)} under {NEAR_MISS_M:g} m short)")
    return text + f", {counts['timeout']} time-outs of {counts['episodes']} episodes"


def format_table(result: EvalResult) -> str:
    """A plain-text table: one row per category, then the mean over categories."""
    houses = {"eval": "unseen", "val": "VALIDATION (unseen, train furniture models)",
              "val_unseen": "VALIDATION (unseen, the eval houses' furniture models)"}.get(
        result.house_range, "TRAIN (demonstration episodes)")
    lines = [f"{result.policy} on {result.split}/{result.preset} stages {result.stages} ({houses} houses, "
             f"max {result.max_steps} steps"
             + (f", sampled actions at temperature {result.temperature:g}" if result.decoding == "sample" else "")
             + (f", stop only at p(stop) >= {result.stop_threshold:g}" if result.stop_threshold > 0 else "")
             + (f", stop only where the goal detector sees the goal (p >= {result.stop_gate:g})"
                if result.stop_gate > 0 else "")
             + (f", stop only where the goal detector puts the goal within {result.stop_distance:g} m"
                if result.stop_distance > 0 else "")
             + (f", a stop with the goal beyond {result.stop_approach:g} m walks forward first"
                if result.stop_approach > 0 else "")
             + (f", a stop with the goal beyond {result.stop_walk:g} m walks there on the agent's map first"
                if result.stop_walk > 0 else "")
             + ")",
             f"{'category':<18}{'episodes':>9}{'SR':>8}{'SPL':>8}{'SoftSPL':>9}"]
    for category, m in result.per_category.items():
        lines.append(f"{category:<18}{m['episodes']:>9}{m['sr']:>8.1f}{m['spl']:>8.1f}{m['soft_spl']:>9.1f}")
    lines.append(f"{'mean':<18}{len(result.episodes):>9}{result.sr:>8.1f}{result.spl:>8.1f}{result.soft_spl:>9.1f}")
    lines.append(format_outcomes(outcome_counts(result.episodes)))
    rate = result.steps / result.seconds if result.seconds > 0 else float("nan")
    lines.append(f"{result.steps} steps in {result.seconds:.1f} s ({rate:.1f} steps/s, {result.workers} workers)")
    return "\n".join(lines)


def save_result(path: str | Path, result: EvalResult) -> Path:
    """Write `result.to_json()` atomically."""
    from cnav_sapien.fileio import atomic_write_bytes

    atomic_write_bytes(path, (json.dumps(result.to_json(), indent=1) + "\n").encode())
    return Path(path)

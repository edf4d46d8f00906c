"""The evaluation entry points: `rollout_episodes` (episodes in, records out; shared with DAgger's on-policy
collection), `evaluate_policy` (the eval-house episodes of some categories, aggregated into an `EvalResult`)
and `run_evaluation` (what `scripts/evaluate_policy.py` does: a checkpoint or a baseline, evaluated and saved)."""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

from tensordict import TensorDict

from agents.config import DecodingOptions
from cnav_sapien.constants import NAV
from cnav_sapien.episodes import Episode, save_episodes

from .episodes import EVAL_HOUSE_RANGES, episode_seed, eval_episodes, resolve_stages
from .records import EpisodeRecord, EvalResult, EvaluationError, aggregate, save_result
from .rollout import RolloutPolicy, StepLabels, check_compatible, check_decoding, check_stop_gate, policy_name, run_here
from .workers import backbones_spec, policy_spec, run_workers


class Rollout(NamedTuple):
    """What `rollout_episodes` returns."""

    records: list[EpisodeRecord]
    """one per episode, in episode order"""
    trajectories: list[TensorDict]
    """the recorded steps per episode, in episode order, when `labels` is given (else [])"""
    seconds: float
    """wall seconds"""
    timing: dict[str, float]
    """worker-seconds per phase (`rollout.TIMING_PHASES`, "other", "total", and "steps"), summed over workers"""


def evaluate_policy(
    policy: RolloutPolicy, backbones, *, split: str, preset: str, categories: Sequence[str] | None,
    stages: Sequence[int] | None = None, workers: int = 1, max_steps: int = NAV.max_episode_steps, seed: int = 0,
    video_dir: str | Path | None = None, topdown_dir: str | Path | None = None, episodes_limit: int | None = None,
    library: str | None = None, progress: bool = True, image_size: int | None = None, batch_envs: int = 4,
    house_range: str = "eval", decoding_options: DecodingOptions | None = None,
) -> EvalResult:
    """Roll `policy` out on the eval-house episodes of `categories` and return the metrics.

    Args:
        policy: a `NavPolicy` (put in eval mode for the run) or any `RolloutPolicy` (baselines).
        backbones: `FrozenBackbones` whose output sizes match the policy's `rgb_dim` / `depth_dim`; may be
            None for policies with `needs_features = False`.
        categories: goal categories to evaluate (None: all of `stages`); stages: where their episodes come
            from (None: the stages introducing them).
        workers: processes (spawned, one torch thread each); results equal those of `workers=1`.
        max_steps: actions per episode at most (an episode also ends on `stop`).
        seed: seeds stochastic policies through the per-episode `episode_seed` observation key.
        video_dir / topdown_dir: write `<episode_id>.mp4` (RGB | depth) / `<episode_id>.png` (path) there.
        episodes_limit: at most this many episodes per category (the first in file order).
        image_size: camera resolution (None: the preset's); batch_envs: episodes run in lockstep per process.
        house_range: "eval" (unseen houses: every reported number), "val" (unseen houses with the train
            furniture models: for choosing settings, and to tell new-house from new-model failures) or "train"
            (the demonstration episodes of the train houses: how well the policy fits its own data).
        decoding_options: how actions are picked (`agents.config.DecodingOptions`; None: greedy, no stop
            rule). Its fields:
        decoding: "greedy" (argmax, the default) or "sample" (softmax(logits / temperature), one generator
            per episode seeded by its `episode_seed`); temperature: > 0, used by "sample" only.
        stop_threshold: in [0, 1): `stop` is only taken where its probability (softmax at temperature 1) is at
            least this; elsewhere the best (or a sampled) other action. 0 (the default) never overrides.
        stop_gate: in [0, 1), policies with goal cues only: `stop` is only taken where the policy's goal
            detector gives the goal category p(visible) >= this in the current frame (a stop verified by the
            detector); elsewhere the best (or a sampled) other action. 0 (the default) never overrides.
        stop_distance: metres >= 0, policies with goal cues only: `stop` is only taken where the goal
            detector's distance estimate for the goal is at most this (p(visible) says "in view within 4 m",
            success needs ~1 m); 0 (the default) never overrides.
        stop_approach: metres >= 0, policies with goal cues only: where the policy takes `stop` but the goal
            detector puts the goal farther than this, walk forward (whatever the policy says) until the
            detector puts it within this or `rollout.APPROACH_STEPS` steps are spent, then stop; each record
            counts its `approach_steps`. 0 (the default) never overrides; not together with `stop_distance`.
        stop_walk: metres > 0, policies with goal cues only: where the policy takes `stop` with the goal
            detector's sighting (placed on the agent's own depth map) farther than this, walk to a reachable
            cell within this of it on that map, around obstacles (`agents.stop_walk`), then stop; each record
            counts its `walk_steps`. 0 (the default) never overrides; not together with `stop_distance` or
            `stop_approach`.
    """
    from cnav_sapien.presets import get_preset

    if workers < 1 or batch_envs < 1 or max_steps < 1:
        raise EvaluationError(f"workers ({workers}), batch_envs ({batch_envs}) and max_steps ({max_steps}) "
                              f"must be >= 1")
    stages, categories = resolve_stages(split, categories, stages)
    p = get_preset(preset)
    image_size = int(image_size or p.image_size)
    check_compatible(policy, backbones, max_steps)
    if house_range not in EVAL_HOUSE_RANGES:
        raise EvaluationError(f"house_range must be one of {', '.join(EVAL_HOUSE_RANGES)}, got {house_range!r}")
    decoding_options = decoding_options or DecodingOptions()
    check_decoding(decoding_options)
    check_stop_gate(policy, decoding_options)
    episodes = eval_episodes(split, preset, stages, categories, library=library, episodes_limit=episodes_limit,
                             house_range=house_range)
    records, _, seconds, timing = rollout_episodes(
        policy, backbones, episodes, split=split, preset=preset, workers=workers, max_steps=max_steps, seed=seed,
        video_dir=video_dir, topdown_dir=topdown_dir, library=library, progress=progress, image_size=image_size,
        batch_envs=batch_envs, house_range=house_range, decoding_options=decoding_options)
    per_category, sr, spl, soft_spl = aggregate(records, categories)
    return EvalResult(
        policy=policy_name(policy), split=split, preset=preset, stages=list(stages), categories=list(categories),
        max_steps=max_steps, seed=seed, image_size=image_size, workers=workers, batch_envs=batch_envs,
        episodes=records, per_category=per_category, sr=sr, spl=spl, soft_spl=soft_spl, seconds=seconds,
        steps=sum(r.steps for r in records),
        videos=[str(Path(video_dir) / f"{e.episode_id}.mp4") for e in episodes] if video_dir else [],
        topdowns=[str(Path(topdown_dir) / f"{e.episode_id}.png") for e in episodes] if topdown_dir else [],
        house_range=house_range, **_recorded(decoding_options), timing_s={k: round(v, 2) for k, v in timing.items()})


def _recorded(options: DecodingOptions) -> dict[str, Any]:
    """The decoding fields as `EvalResult` stores them (numbers as floats, so the JSON reads the same whether
    a flag was given as 1 or 1.0)."""
    return {k: v if isinstance(v, str) else float(v) for k, v in options.decoding_kwargs().items()}


def rollout_episodes(
    policy: RolloutPolicy, backbones, episodes: Sequence[Episode], *, split: str, preset: str, workers: int = 1,
    max_steps: int = NAV.max_episode_steps, seed: int = 0, video_dir: str | Path | None = None,
    topdown_dir: str | Path | None = None, library: str | None = None, progress: bool = True,
    image_size: int = 128, batch_envs: int = 4, house_range: str = "eval",
    decoding_options: DecodingOptions | None = None, labels: StepLabels | None = None, expert: str = "shortest",
    desc: str | None = None, recolor_objects: float = 0.0,
) -> Rollout:
    """Play `episodes` (of `house_range` houses) with `policy`: their records, the recorded trajectories when
    `labels` is given, the wall seconds and where the workers' time went (`Rollout`); `decoding_options` as in
    `evaluate_policy`. `evaluate_policy` and the on-policy collection of `agents.dagger` both go through here,
    so they roll out identically.
    `recolor_objects`: each object of the houses gets random part colours with this probability (the env's
    domain randomisation; DAgger's `rollout_recolor`)."""
    from tqdm import tqdm

    seeds = [episode_seed(seed, e.episode_id) for e in episodes]
    groups = [list(range(i, min(i + batch_envs, len(episodes)))) for i in range(0, len(episodes), batch_envs)]
    tmp = Path(tempfile.mkdtemp(prefix="cnav-eval-"))
    episodes_file = tmp / "episodes.json"
    save_episodes(episodes_file, episodes)
    runner_kwargs = dict(episodes_path=str(episodes_file), image_size=image_size, preset=preset, split=split,
                         library=library, batch_envs=min(batch_envs, len(episodes)), max_steps=max_steps,
                         video_dir=None if video_dir is None else str(video_dir),
                         topdown_dir=None if topdown_dir is None else str(topdown_dir), house_range=house_range,
                         decoding_options=decoding_options or DecodingOptions(), labels=labels, expert=expert,
                         recolor_objects=recolor_objects)
    os.environ.setdefault("LP_NUM_THREADS", "1")
    bar = tqdm(total=len(episodes), desc=desc or f"eval {policy_name(policy)}", disable=not progress)
    start = time.perf_counter()
    was_training = getattr(policy, "training", False)
    try:
        if workers == 1:
            records, trajectories, timing = run_here(policy, backbones, runner_kwargs, groups, episodes, seeds, bar)
        else:
            task = {"policy": policy_spec(policy), "backbones": backbones_spec(backbones), "runner": runner_kwargs,
                    "episodes": episodes, "seeds": seeds}
            records, trajectories, timing = run_workers(workers, groups, task, bar)
    finally:
        bar.close()
        shutil.rmtree(tmp, ignore_errors=True)
        if was_training:
            policy.train()
    seconds = time.perf_counter() - start
    ordered = [trajectories[i] for i in range(len(episodes))] if labels is not None else []
    return Rollout([records[i] for i in range(len(episodes))], ordered, seconds, timing)


def run_evaluation(*, checkpoint: str | Path | None = None, baseline: str | None = None, arch: str | None = None,
                   backbones_dir: str | Path | None = None, baseline_kwargs: Mapping[str, Any] | None = None,
                   out: str | Path | None = None, ensemble: Sequence[str | Path] = (),
                   ensemble_combine: str = "mixture", **eval_kwargs: Any) -> EvalResult:
    """What `scripts/evaluate_policy.py` does: load a policy checkpoint (checked against `arch` when given), or
    two or more as one `agents.ensemble.PolicyEnsemble` (`ensemble`, combined by `ensemble_combine`), with its
    backbones (`backbones_dir`, default the shipped ones), or build a baseline, evaluate it with
    `evaluate_policy(**eval_kwargs)` and write the JSON to `out` when given."""
    if sum((checkpoint is not None, baseline is not None, bool(ensemble))) != 1:
        raise EvaluationError("give exactly one of --checkpoint PATH, --ensemble PATH PATH [...] or --baseline NAME")
    if checkpoint is not None or ensemble:
        from agents.backbones import load_backbones
        from agents.bc import load_policy
        from agents.ensemble import load_ensemble
        from agents.pretrain import default_backbones
        from agents.registry import check_arch

        arch = None if arch is None else check_arch(arch)
        policy = (load_policy(checkpoint, arch) if checkpoint is not None
                  else load_ensemble(list(ensemble), arch, ensemble_combine))
        backbones = load_backbones(backbones_dir) if backbones_dir is not None else default_backbones()
    else:
        from agents.baselines import make_baseline

        policy = make_baseline(baseline, **dict(baseline_kwargs or {}))
        backbones = None
        if getattr(policy, "needs_features", False):  # the frontier agent's goal detector reads their features
            from agents.backbones import load_backbones
            from agents.pretrain import default_backbones

            backbones = load_backbones(backbones_dir) if backbones_dir is not None else default_backbones()
    result = evaluate_policy(policy, backbones, **eval_kwargs)
    if out is not None:
        save_result(out, result)
    return result

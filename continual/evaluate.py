"""Closed-loop evaluation of a navigation policy in unseen (eval-range) houses.

Why closed loop: behaviour cloning is trained on expert prefixes, but success depends on where the
policy's *own* actions take it; only rolling it out in the simulator measures SR / SPL (paper Sec. 5).

Per step, for every running episode: the frozen backbones encode the RGB-D frame (`encode_frames`),
a `BevMapper` accumulates the egocentric map (bev arch), the step observations go into one TensorDict,
`policy.act` returns logits and the action is their argmax (`decoding="greedy"`, the default, as the paper
evaluates) or, with `decoding="sample"`, a draw from softmax(logits / temperature) by a generator seeded with
the episode's seed (so sampled episodes are reproducible too, whatever the grouping or number of workers;
imitation-learned ObjectNav agents are often rolled out this way, e.g. Habitat-Web, because sampling breaks
the loops and premature stops a greedy policy repeats). An episode ends when the policy
calls `stop` or after `max_steps` actions. Episodes come from `get_episodes(split, stage, "eval", preset)`
of the stages holding the requested categories, in file order (grouped by house).

Batching: `batch_envs` episodes run in lockstep in one process (one env each, one batched `act` and one
batched `encode_frames` per step; the policy's rollout contract needs episodes that start together);
finished slots stop stepping their env and their actions are ignored. Episodes are cut into consecutive
groups of `batch_envs`; with `workers > 1` whole groups are dealt to spawned worker processes in contiguous
blocks (one torch thread each), so every episode is computed in the same group with the same kernels
whatever the number of workers and the results equal those of `workers=1`.

Metrics (percent): SR = 100 * mean success, SPL = 100 * mean SPL, SoftSPL likewise, first over the episodes
of a category, then over categories (the paper's per-category averaging; every category weighs the same).

Examples:
    >>> from agents.baselines import RandomPolicy
    >>> from continual.evaluate import evaluate_policy
    >>> result = evaluate_policy(RandomPolicy(seed=0), None, split="hm3d", preset="tiny",
    ...                          categories=["bed"], max_steps=20, episodes_limit=1, image_size=32,
    ...                          progress=False)  # doctest: +SKIP
    >>> sorted(result.per_category)  # doctest: +SKIP
    ['bed']
"""

from __future__ import annotations

import json
import math
import os
import queue as queue_lib
import shutil
import tempfile
import time
import traceback
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
import torch
from tensordict import TensorDict

from cnav_sapien.constants import ENV_ID, NAV, NUM_ACTIONS, STOP
from cnav_sapien.episodes import Episode, get_episodes, save_episodes
from cnav_sapien.splits import NUM_STAGES, check_category, check_split, split_categories, stage_categories

if TYPE_CHECKING:
    from .dagger import OnPolicyLabels

VIDEO_FPS = 10
VIDEO_MAX_DEPTH_M = 5.0


class EvaluationError(ValueError):
    """Bad evaluation arguments (category not in the split, policy / backbone mismatch, ...)."""


class RolloutPolicy(Protocol):
    """What `evaluate_policy` needs: `NavPolicy` and the baselines of `agents.baselines` have it.

    Optional attributes: `needs_features` (False: skip the backbones), `needs_expert` (True: the env adds
    the shortest-path expert's action to the observations as `expert_action`), `arch` (a name; "bev" gets
    a `bev_map`), `spec()` (a picklable description for worker processes).
    """

    def initial_state(self, batch_size: int) -> object: ...

    def act(self, step_obs: Mapping[str, torch.Tensor], state: object) -> tuple[torch.Tensor, object]: ...


# ---------------------------------------------------------------------------------------------- records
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


DECODINGS = ("greedy", "sample")  # how an action is chosen from the policy's logits
EVAL_HOUSE_RANGES = ("eval", "val", "train")  # what a policy may be evaluated on (pretrain houses: backbones only)


def format_table(result: EvalResult) -> str:
    """A plain-text table: one row per category, then the mean over categories."""
    houses = {"eval": "unseen", "val": "VALIDATION (unseen, train furniture models)"}.get(
        result.house_range, "TRAIN (demonstration episodes)")
    lines = [f"{result.policy} on {result.split}/{result.preset} stages {result.stages} ({houses} houses, "
             f"max {result.max_steps} steps"
             + (f", sampled actions at temperature {result.temperature:g}" if result.decoding == "sample" else "")
             + (f", stop only at p(stop) >= {result.stop_threshold:g}" if result.stop_threshold > 0 else "")
             + (f", stop only where the goal detector sees the goal (p >= {result.stop_gate:g})"
                if result.stop_gate > 0 else "")
             + ")",
             f"{'category':<18}{'episodes':>9}{'SR':>8}{'SPL':>8}{'SoftSPL':>9}"]
    for category, m in result.per_category.items():
        lines.append(f"{category:<18}{m['episodes']:>9}{m['sr']:>8.1f}{m['spl']:>8.1f}{m['soft_spl']:>9.1f}")
    lines.append(f"{'mean':<18}{len(result.episodes):>9}{result.sr:>8.1f}{result.spl:>8.1f}{result.soft_spl:>9.1f}")
    lines.append(format_outcomes(outcome_counts(result.episodes)))
    rate = result.steps / result.seconds if result.seconds > 0 else float("nan")
    lines.append(f"{result.steps} steps in {result.seconds:.1f} s ({rate:.1f} steps/s, {result.workers} workers)")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- episodes
def resolve_stages(split: str, categories: Sequence[str] | None, stages: Sequence[int] | None
                   ) -> tuple[list[int], list[str]]:
    """The stages to read episodes from and the categories to evaluate, checked against the split.

    categories None: every category of `stages` (all four stages when both are None); stages None: the
    stages that introduce the given categories.
    """
    check_split(split)
    if stages is not None:
        stages = sorted({int(s) for s in stages})
        bad = [s for s in stages if not 1 <= s <= NUM_STAGES]
        if bad or not stages:
            raise EvaluationError(f"unknown stage {bad[0] if bad else stages!r} (expected some of: 1, 2, 3, 4)")
    if categories is None:
        stages = stages or list(range(1, NUM_STAGES + 1))
        return stages, [c for s in stages for c in stage_categories(split, s)]
    categories = list(dict.fromkeys(categories))
    if not categories:
        raise EvaluationError("no categories to evaluate")
    in_split = split_categories(split)
    for c in categories:
        check_category(c)
        if c not in in_split:
            raise EvaluationError(f"category {c!r} is not in split {split!r} (expected some of: {', '.join(in_split)})")
    holding = [s for s in range(1, NUM_STAGES + 1) if set(stage_categories(split, s)) & set(categories)]
    if stages is None:
        stages = holding
    else:
        offered = [c for s in stages for c in stage_categories(split, s)]
        missing = [c for c in categories if c not in offered]
        if missing:
            raise EvaluationError(f"category {missing[0]!r} is not introduced by stages {stages} of {split!r} "
                                  f"(those have: {', '.join(offered)})")
    order = [c for s in stages for c in stage_categories(split, s) if c in categories]
    return list(stages), order


def eval_episodes(split: str, preset: str, stages: Sequence[int], categories: Sequence[str], *,
                  library: str | None = None, episodes_limit: int | None = None,
                  house_range: str = "eval") -> list[Episode]:
    """Episodes of `categories` in the eval (unseen) houses of `stages`, in file order; with `episodes_limit`
    the first that many of each category. `house_range="train"`: the demonstration episodes of the train
    houses instead (a check of fitting, never a benchmark number); `"val"`: unseen validation houses with the
    train furniture models (for choosing settings without looking at the eval houses)."""
    if episodes_limit is not None and episodes_limit < 1:
        raise EvaluationError(f"episodes_limit {episodes_limit} must be >= 1")
    wanted = set(categories)
    out: list[Episode] = []
    counts: dict[str, int] = {}
    for stage in stages:
        for e in get_episodes(split, stage, house_range, preset, library=library):
            if e.goal_category not in wanted:
                continue
            if episodes_limit is not None and counts.get(e.goal_category, 0) >= episodes_limit:
                continue
            counts[e.goal_category] = counts.get(e.goal_category, 0) + 1
            out.append(e)
    if not out:
        raise EvaluationError(f"no eval episodes for categories {list(categories)} in stages {list(stages)}")
    return out


def episode_seed(seed: int, episode_id: str) -> int:
    """The per-episode seed handed to stochastic policies (`episode_seed` key): independent of batching."""
    return zlib.crc32(f"{seed}:{episode_id}".encode())


# ---------------------------------------------------------------------------------------------- pictures
def _video_frame(rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
    grey = (np.clip(depth[..., 0] / VIDEO_MAX_DEPTH_M, 0.0, 1.0) * 255).astype(np.uint8)
    return np.concatenate([rgb, np.repeat(grey[..., None], 3, axis=-1)], axis=1)


def write_video(path: Path, frames: Sequence[np.ndarray], fps: int = VIDEO_FPS) -> Path:
    """An mp4 (H.264 through imageio-ffmpeg) of `frames`, written to a temporary name and renamed."""
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    with imageio.get_writer(tmp, fps=fps, codec="libx264", macro_block_size=1, quality=7) as writer:
        for frame in frames:
            writer.append_data(frame)
    os.replace(tmp, path)
    return path


def draw_episode_topdown(house, episode: Episode, poses: Sequence[tuple[float, float]], record: EpisodeRecord,
                         path: Path) -> Path:
    """Top-down picture of one evaluation episode: navigable area, goal region and objects, walls, the
    policy's path (blue, start green, end red or green on success) and the expert's shortest path (dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon as MplPolygon

    from cnav_sapien.geodesic import object_footprints
    from cnav_sapien.pictures import expert_path

    spec, grid = house.spec, house.geo.grid
    fig, ax = plt.subplots(figsize=(6, 6 * spec.depth / max(spec.width, 1e-6) + 0.6), dpi=100)
    extent = (grid.x0, grid.x0 + grid.shape[1] * grid.cell, grid.y0, grid.y0 + grid.shape[0] * grid.cell)
    ax.imshow(np.where(grid.navigable, 1.0, 0.55), origin="lower", extent=extent, cmap="Greys_r", vmin=0, vmax=1,
              zorder=0)
    region = house.geo.goal_region(episode.goal_category)
    ax.imshow(np.ma.masked_where(~region, np.ones(grid.shape)), origin="lower", extent=extent, cmap="autumn",
              alpha=0.35, zorder=1)
    for wall in spec.walls:
        ax.plot([wall.x0, wall.x1], [wall.y0, wall.y1], color="black", lw=2, zorder=3)
    for obj in spec.objects:
        if obj.category != episode.goal_category:
            continue
        _, hull = object_footprints(obj, spec.library)
        if hull is not None:
            ax.add_patch(MplPolygon(hull, closed=True, fc="#d62728", ec="black", lw=0.5, zorder=2))
    expert, _ = expert_path(house, episode)
    ax.plot([p[0] for p in expert], [p[1] for p in expert], "--", color="#555555", lw=1.2, zorder=4,
            label="expert")
    xs, ys = [p[0] for p in poses], [p[1] for p in poses]
    ax.plot(xs, ys, color="#1f77b4", lw=2, zorder=5, label="policy")
    ax.plot(xs[0], ys[0], "o", color="#2ca02c", ms=7, zorder=6, label="start")
    ax.plot(xs[-1], ys[-1], "*" if record.success else "X", color="#2ca02c" if record.success else "#d62728",
            ms=11, zorder=6, label="end")
    ax.set_aspect("equal")
    ax.set_xlim(-0.3, spec.width + 0.3)
    ax.set_ylim(-0.3, spec.depth + 0.3)
    ax.legend(loc="lower right", fontsize=7)
    ax.set_title(f"{episode.episode_id}: {'success' if record.success else 'failure'}, {record.steps} steps, "
                 f"SPL {record.spl:.2f}", fontsize=8)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    fig.tight_layout()
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)
    return path


# ---------------------------------------------------------------------------------------------- rollout
class EpisodeRunner:
    """Runs groups of episodes in lockstep on `batch_envs` envs of one process (see the module docstring)."""

    def __init__(self, policy: RolloutPolicy, backbones, *, episodes_path: str, image_size: int, preset: str,
                 split: str, library: str | None, batch_envs: int, max_steps: int,
                 video_dir: str | None = None, topdown_dir: str | None = None, house_range: str = "eval",
                 decoding: str = "greedy", temperature: float = 1.0, stop_threshold: float = 0.0,
                 stop_gate: float = 0.0, labels: OnPolicyLabels | None = None, expert: str = "shortest"):
        import gymnasium as gym

        import cnav_sapien  # noqa: F401  (registers the env)

        self.policy = policy
        self.backbones = backbones
        self.max_steps = max_steps
        self.decoding = decoding
        self.temperature = float(temperature)
        self.stop_threshold = float(stop_threshold)
        self.needs_features = getattr(policy, "needs_features", True)
        self.needs_depth = getattr(policy, "needs_depth", False)  # map agents: raw depth, tilt, active rows
        self.labels = labels
        self.needs_expert = getattr(policy, "needs_expert", False) or labels is not None
        self.bev = getattr(policy, "arch", None) == "bev"
        encoder = getattr(policy, "encoder", None)
        self.detector = getattr(encoder, "goal_detector", None)  # goal-cue policies: recorded per episode
        self.stop_gate = float(stop_gate)
        check_stop_gate(policy, self.stop_gate)
        self.trajectories: list[TensorDict] = []  # with `labels`: those of the last group, in its order
        self.video_dir = Path(video_dir) if video_dir else None
        self.topdown_dir = Path(topdown_dir) if topdown_dir else None
        params = list(policy.parameters()) if hasattr(policy, "parameters") else []
        self.device = params[0].device if params else torch.device("cpu")
        self.envs = [gym.make(ENV_ID, split=split, preset=preset, house_range=house_range, episodes_path=episodes_path,
                              image_size=image_size, library=library, expert_observation=self.needs_expert,
                              expert=expert, max_episode_steps=max_steps) for _ in range(batch_envs)]

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def _features(self, obs: list[dict], rows: list[int], last: dict[str, torch.Tensor] | None
                  ) -> tuple[torch.Tensor, torch.Tensor]:
        n = len(obs)
        if not self.needs_features:
            return torch.zeros(n, 0), torch.zeros(n, 0)
        rgb = torch.cat([obs[k]["rgb"] for k in rows])
        depth = torch.cat([obs[k]["depth"] for k in rows])
        rgb_feat, depth_feat = self.backbones.encode_frames(rgb, depth)
        if last is None:
            return rgb_feat, depth_feat
        out_rgb, out_depth = last["rgb_feat"].clone(), last["depth_feat"].clone()
        out_rgb[rows], out_depth[rows] = rgb_feat.to(out_rgb.device), depth_feat.to(out_depth.device)
        return out_rgb, out_depth

    def _step_obs(self, obs: list[dict], rows: list[int], last: TensorDict | None, mapper, seeds: torch.Tensor
                  ) -> TensorDict:
        """The policy's inputs for all rows (`rows`: those still playing; finished rows keep their last
        features). Policies with `needs_depth` also get `depth`, `tilt` and `active` (which rows play)."""
        n = len(obs)
        rgb_feat, depth_feat = self._features(obs, rows, last)
        data = {
            "rgb_feat": rgb_feat, "depth_feat": depth_feat,
            "gps": torch.cat([o["gps"] for o in obs]).float(),
            "compass": torch.cat([o["compass"] for o in obs]).float(),
            "prev_action": torch.cat([o["prev_action"] for o in obs]).reshape(n).long(),
            "objectgoal": torch.cat([o["objectgoal"] for o in obs]).reshape(n).long(),
            "episode_seed": seeds,
        }
        if self.needs_expert:
            data["expert_action"] = torch.cat([o["expert_action"] for o in obs]).reshape(n).long()
        if self.needs_depth:
            data["depth"] = torch.cat([o["depth"] for o in obs]).float()
            data["tilt"] = torch.cat([o["tilt"] for o in obs]).reshape(n).float()
            data["active"] = torch.zeros(n, dtype=torch.bool)
            data["active"][rows] = True
        if self.bev:
            data["bev_map"] = mapper.step(torch.cat([o["depth"] for o in obs]), data["gps"], data["compass"],
                                          torch.cat([o["tilt"] for o in obs]).reshape(n))
        return TensorDict(data, batch_size=[n]).to(self.device)

    def _choose(self, logits: torch.Tensor, generators: list[torch.Generator] | None,
                goal_visible: list[float] | None = None) -> tuple[list[int], list[float]]:
        """One action per row: argmax, or a draw of row k by generator k (rows never share randomness); and
        each row's p(stop). Rows whose p(stop) is under `stop_threshold`, or whose goal detector's p(visible)
        is under `stop_gate`, choose among the other actions."""
        logits = logits.detach().float().cpu()
        stop_probs = torch.softmax(logits, dim=-1)[:, STOP]
        if self.stop_threshold > 0:
            logits = logits.clone()
            logits[stop_probs < self.stop_threshold, STOP] = -math.inf
        if self.stop_gate > 0 and goal_visible is not None:
            logits = logits.clone()
            logits[torch.tensor(goal_visible) < self.stop_gate, STOP] = -math.inf
        if generators is None:
            return logits.argmax(-1).tolist(), stop_probs.tolist()
        probs = torch.softmax(logits / self.temperature, dim=-1)
        return ([int(torch.multinomial(probs[k], 1, generator=g)) for k, g in enumerate(generators)],
                stop_probs.tolist())

    def _goal_answer(self, last: TensorDict) -> tuple[list[float], list[float]] | None:
        """The detector's p(visible) and distance (metres) for each row's goal, or None without a detector."""
        if self.detector is None:
            return None
        from agents.goal_cues import DISTANCE_SCALE

        with torch.inference_mode():
            cues = self.detector.cue_vector(last["rgb_feat"], last["depth_feat"], last["objectgoal"]).float().cpu()
        return cues[:, 0].tolist(), (cues[:, 1] * DISTANCE_SCALE).tolist()

    def _record_step(self, steps: list[dict], last: TensorDict, k: int, obs: dict, t: int, policy_action: int,
                     seed: int) -> int:
        """Keep row k of this step's policy inputs with the expert's action as the label (`action`, the
        feature cache's BC target) and return the action to execute (`OnPolicyLabels.executed`)."""
        label = int(last["expert_action"][k])
        row = {key: last[key][k].cpu() for key in ("rgb_feat", "depth_feat", "gps", "compass", "prev_action",
                                                    "objectgoal")}
        row.update(tilt=obs["tilt"].reshape(1).float(), action=torch.tensor(label), step=torch.tensor(t),
                   policy_action=torch.tensor(int(policy_action)))
        if self.bev:
            row["bev_map"] = last["bev_map"][k].cpu().to(torch.float16)
        steps.append(row)
        return self.labels.executed(seed, t, int(policy_action), label)

    def run_group(self, indices: Sequence[int], episodes: Sequence[Episode], seeds: Sequence[int]
                  ) -> list[EpisodeRecord]:
        """Play episodes `indices` (positions in the env's episode file) together; one record each (and,
        with `labels`, one trajectory each in `self.trajectories`)."""
        from agents.bev_map import BevMapper

        self.trajectories = []
        n = len(indices)
        envs = self.envs[:n]
        obs = [env.reset(options={"episode_index": int(i)})[0] for env, i in zip(envs, indices, strict=True)]
        seeds_t = torch.tensor([s & 0x7FFF_FFFF_FFFF_FFFF for s in seeds], dtype=torch.int64)
        mapper = BevMapper(n) if self.bev else None
        generators = [torch.Generator().manual_seed(int(s)) for s in seeds_t] if self.decoding == "sample" else None
        state = self.policy.initial_state(n)
        active = [True] * n
        steps = [0] * n
        stop_probs = [0.0] * n
        goal_seen: list[tuple[float, float] | None] = [None] * n
        infos: list[dict | None] = [None] * n
        poses = [[env.unwrapped.agent_pose[:2]] for env in envs]
        frames = [[_video_frame(o["rgb"][0].numpy(), o["depth"][0].numpy())] for o in obs] if self.video_dir else None
        recorded: list[list[dict]] | None = [[] for _ in range(n)] if self.labels is not None else None
        last = None
        while any(active):
            rows = [k for k in range(n) if active[k]]
            last = self._step_obs(obs, rows, last, mapper, seeds_t)
            with torch.inference_mode():
                logits, state = self.policy.act(last, state)
            if logits.shape != (n, NUM_ACTIONS):
                raise EvaluationError(f"policy.act returned logits of shape {tuple(logits.shape)}, "
                                      f"expected {(n, NUM_ACTIONS)}")
            answer = self._goal_answer(last)
            actions, p_stop = self._choose(logits, generators, None if answer is None else answer[0])
            if recorded is not None:
                for k in rows:
                    actions[k] = self._record_step(recorded[k], last, k, obs[k], steps[k], actions[k], seeds[k])
            for k in rows:
                obs[k], _, terminated, truncated, info = envs[k].step(int(actions[k]))
                steps[k] += 1
                stop_probs[k] = p_stop[k]
                if answer is not None:
                    goal_seen[k] = (answer[0][k], answer[1][k])
                poses[k].append(envs[k].unwrapped.agent_pose[:2])
                if frames is not None:
                    frames[k].append(_video_frame(obs[k]["rgb"][0].numpy(), obs[k]["depth"][0].numpy()))
                if bool(terminated) or bool(truncated) or steps[k] >= self.max_steps:
                    active[k] = False
                    infos[k] = info
        records = []
        for k, episode in enumerate(episodes):
            info = infos[k]
            d = float(info["distance_to_goal"][0])
            record = EpisodeRecord(
                episode_id=episode.episode_id, category=episode.goal_category, house_seed=episode.house_seed,
                success=bool(info["success"][0]), spl=float(info["spl"][0]), soft_spl=float(info["soft_spl"][0]),
                steps=steps[k], distance_to_goal=d if math.isfinite(d) else None,
                geodesic_distance=float(episode.geodesic_distance), path_length=float(info["path_length"][0]),
                called_stop=bool(info["called_stop"][0]), stop_prob=stop_probs[k],
                goal_visible=None if goal_seen[k] is None else goal_seen[k][0],
                goal_distance=None if goal_seen[k] is None else goal_seen[k][1])
            records.append(record)
            if recorded is not None:
                self.trajectories.append(_stack_steps(recorded[k]))
            if frames is not None:
                write_video(self.video_dir / f"{episode.episode_id}.mp4", frames[k])
            if self.topdown_dir is not None:
                draw_episode_topdown(envs[k].unwrapped.house, episode, poses[k], record,
                                     self.topdown_dir / f"{episode.episode_id}.png")
        finish = getattr(self.policy, "finish_episodes", None)  # e.g. the frontier agent's map pictures
        if finish is not None:
            finish(state, [e.episode_id for e in episodes], [r.success for r in records])
        return records


# ---------------------------------------------------------------------------------------------- workers
def policy_spec(policy: RolloutPolicy) -> dict[str, Any]:
    """A picklable description of `policy` for worker processes: a `NavPolicy` as arch + config + state
    dict, a baseline as its `spec()`, anything else pickled as it is."""
    from agents.policy import NavPolicy
    from agents.registry import make_policy

    if isinstance(policy, NavPolicy):
        state = {k: v.detach().cpu() for k, v in policy.state_dict().items()}
        if set(make_policy(policy.arch, policy.config).state_dict()) == set(state):
            return {"kind": "nav", "arch": policy.arch, "config": policy.config.to_dict(), "state_dict": state}
    if hasattr(policy, "spec"):
        return {"kind": "baseline", **policy.spec()}
    return {"kind": "object", "policy": policy}


def build_policy(spec: Mapping[str, Any]) -> RolloutPolicy:
    """The policy `policy_spec` described, in eval mode."""
    if spec["kind"] == "nav":
        from agents.policy import PolicyConfig
        from agents.registry import make_policy

        policy = make_policy(spec["arch"], PolicyConfig.from_dict(spec["config"]))
        policy.load_state_dict(spec["state_dict"])
        return policy.eval()
    if spec["kind"] == "baseline":
        from agents.baselines import make_baseline

        return make_baseline(spec["name"], **spec.get("kwargs", {}))
    return spec["policy"]


def backbones_spec(backbones) -> dict[str, Any] | None:
    """Small backbones as config + state dict; others (open_clip) pickled as they are."""
    if backbones is None:
        return None
    if getattr(backbones, "kind", None) == "small":
        return {"kind": "small", "config": dict(backbones.config),
                "state_dict": {k: v.detach().cpu() for k, v in backbones.state_dict().items()}}
    return {"kind": "object", "backbones": backbones}


def build_backbones(spec: Mapping[str, Any] | None):
    if spec is None:
        return None
    if spec["kind"] == "small":
        from agents.backbones import SmallBackboneConfig, small_backbones

        backbones = small_backbones(SmallBackboneConfig.from_dict(spec["config"]))
        backbones.load_state_dict(spec["state_dict"])
        return backbones.eval().requires_grad_(False)
    return spec["backbones"]


def _stack_steps(steps: list[dict]) -> TensorDict:
    """One recorded trajectory: the per-step rows stacked along a new leading dimension."""
    return TensorDict({key: torch.stack([s[key] for s in steps]) for key in steps[0]}, batch_size=[len(steps)])


def _run_groups(runner: EpisodeRunner, groups: Sequence[Sequence[int]], episodes: Sequence[Episode],
                seeds: Sequence[int], emit) -> None:
    """Play the groups; `emit(i, record, trajectory)` per episode (trajectory None unless recording)."""
    for group in groups:
        records = runner.run_group(group, [episodes[i] for i in group], [seeds[i] for i in group])
        trajectories = runner.trajectories or [None] * len(records)
        for i, record, trajectory in zip(group, records, trajectories, strict=True):
            emit(i, record, trajectory)


def _worker(rank: int, task: dict[str, Any], results) -> None:
    os.environ["LP_NUM_THREADS"] = "1"
    torch.set_num_threads(1)
    runner = None
    try:
        policy = build_policy(task["policy"])
        backbones = build_backbones(task["backbones"])
        runner = EpisodeRunner(policy, backbones, **task["runner"])
        # trajectories travel as numpy arrays (pickled through the pipe, no shared-memory file handles)
        _run_groups(runner, task["groups"], task["episodes"], task["seeds"],
                    lambda i, record, traj: results.put(("episode", rank, i, (record.to_json(), None if traj is None
                                                         else {k: v.numpy() for k, v in traj.items()}))))
        results.put(("done", rank, None, None))
    except BaseException as e:  # noqa: BLE001 - reported to the parent, which raises
        results.put(("error", rank, None, f"{type(e).__name__}: {e}\n{traceback.format_exc()}"))
    finally:
        if runner is not None:
            runner.close()


def partition(n_groups: int, workers: int) -> list[range]:
    """Contiguous blocks of group indices, one per worker (sizes differ by at most one)."""
    return [range(w * n_groups // workers, (w + 1) * n_groups // workers) for w in range(workers)]


def _run_workers(workers: int, groups: list[list[int]], task: dict[str, Any], bar
                 ) -> tuple[dict[int, EpisodeRecord], dict[int, TensorDict]]:
    import torch.multiprocessing as mp

    ctx = mp.get_context("spawn")
    results = ctx.Queue()
    blocks = [b for b in partition(len(groups), workers) if len(b)]
    procs = []
    for rank, block in enumerate(blocks):
        p = ctx.Process(target=_worker, args=(rank, {**task, "groups": [groups[g] for g in block]}, results),
                        daemon=True)
        p.start()
        procs.append(p)
    records: dict[int, EpisodeRecord] = {}
    trajectories: dict[int, TensorDict] = {}
    done: set[int] = set()
    try:
        while len(done) < len(procs):
            try:
                kind, rank, index, payload = results.get(timeout=2.0)
            except queue_lib.Empty:
                dead = [r for r, p in enumerate(procs) if r not in done and not p.is_alive()]
                if dead:
                    raise RuntimeError(f"evaluation worker {dead[0]} exited with code {procs[dead[0]].exitcode}"
                                       ) from None
                continue
            if kind == "episode":
                record, traj = payload
                records[index] = EpisodeRecord(**record)
                if traj is not None:
                    trajectories[index] = TensorDict({k: torch.from_numpy(v) for k, v in traj.items()},
                                                     batch_size=[record["steps"]])
                bar.update(1)
            elif kind == "done":
                done.add(rank)
            else:
                raise RuntimeError(f"evaluation worker {rank} failed: {payload}")
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
            p.join(timeout=10)
    return records, trajectories


# ---------------------------------------------------------------------------------------------- entry point
def policy_name(policy: RolloutPolicy) -> str:
    return str(getattr(policy, "label", None) or getattr(policy, "arch", None) or type(policy).__name__)


def evaluate_policy(
    policy: RolloutPolicy, backbones, *, split: str, preset: str, categories: Sequence[str] | None,
    stages: Sequence[int] | None = None, workers: int = 1, max_steps: int = NAV.max_episode_steps, seed: int = 0,
    video_dir: str | Path | None = None, topdown_dir: str | Path | None = None, episodes_limit: int | None = None,
    library: str | None = None, progress: bool = True, image_size: int | None = None, batch_envs: int = 4,
    house_range: str = "eval", decoding: str = "greedy", temperature: float = 1.0, stop_threshold: float = 0.0,
    stop_gate: float = 0.0,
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
        decoding: "greedy" (argmax, the default) or "sample" (softmax(logits / temperature), one generator
            per episode seeded by its `episode_seed`); temperature: > 0, used by "sample" only.
        stop_threshold: in [0, 1): `stop` is only taken where its probability (softmax at temperature 1) is at
            least this; elsewhere the best (or a sampled) other action. 0 (the default) never overrides.
        stop_gate: in [0, 1), policies with goal cues only: `stop` is only taken where the policy's goal
            detector gives the goal category p(visible) >= this in the current frame (a stop verified by the
            detector); elsewhere the best (or a sampled) other action. 0 (the default) never overrides.
    """
    from cnav_sapien.presets import get_preset

    if workers < 1 or batch_envs < 1 or max_steps < 1:
        raise EvaluationError(f"workers ({workers}), batch_envs ({batch_envs}) and max_steps ({max_steps}) "
                              f"must be >= 1")
    stages, categories = resolve_stages(split, categories, stages)
    p = get_preset(preset)
    image_size = int(image_size or p.image_size)
    _check_compatible(policy, backbones, max_steps)
    if house_range not in EVAL_HOUSE_RANGES:
        raise EvaluationError(f"house_range must be one of {', '.join(EVAL_HOUSE_RANGES)}, got {house_range!r}")
    check_decoding(decoding, temperature, stop_threshold, stop_gate)
    check_stop_gate(policy, stop_gate)
    episodes = eval_episodes(split, preset, stages, categories, library=library, episodes_limit=episodes_limit,
                             house_range=house_range)
    records, _, seconds = rollout_episodes(
        policy, backbones, episodes, split=split, preset=preset, workers=workers, max_steps=max_steps, seed=seed,
        video_dir=video_dir, topdown_dir=topdown_dir, library=library, progress=progress, image_size=image_size,
        batch_envs=batch_envs, house_range=house_range, decoding=decoding, temperature=temperature,
        stop_threshold=stop_threshold, stop_gate=stop_gate)
    per_category, sr, spl, soft_spl = aggregate(records, categories)
    return EvalResult(
        policy=policy_name(policy), split=split, preset=preset, stages=list(stages), categories=list(categories),
        max_steps=max_steps, seed=seed, image_size=image_size, workers=workers, batch_envs=batch_envs,
        episodes=records, per_category=per_category, sr=sr, spl=spl, soft_spl=soft_spl, seconds=seconds,
        steps=sum(r.steps for r in records),
        videos=[str(Path(video_dir) / f"{e.episode_id}.mp4") for e in episodes] if video_dir else [],
        topdowns=[str(Path(topdown_dir) / f"{e.episode_id}.png") for e in episodes] if topdown_dir else [],
        house_range=house_range, decoding=decoding, temperature=float(temperature),
        stop_threshold=float(stop_threshold), stop_gate=float(stop_gate))


def rollout_episodes(
    policy: RolloutPolicy, backbones, episodes: Sequence[Episode], *, split: str, preset: str, workers: int = 1,
    max_steps: int = NAV.max_episode_steps, seed: int = 0, video_dir: str | Path | None = None,
    topdown_dir: str | Path | None = None, library: str | None = None, progress: bool = True,
    image_size: int = 128, batch_envs: int = 4, house_range: str = "eval", decoding: str = "greedy",
    temperature: float = 1.0, stop_threshold: float = 0.0, stop_gate: float = 0.0,
    labels: OnPolicyLabels | None = None, expert: str = "shortest", desc: str | None = None,
) -> tuple[list[EpisodeRecord], list[TensorDict], float]:
    """Play `episodes` (of `house_range` houses) with `policy`: (records in episode order, the recorded
    trajectories in the same order when `labels` is given (else []), wall seconds). `evaluate_policy` and
    the on-policy collection of `continual.dagger` both go through here, so they roll out identically."""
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
                         decoding=decoding, temperature=temperature, stop_threshold=stop_threshold,
                         stop_gate=stop_gate, labels=labels, expert=expert)
    os.environ.setdefault("LP_NUM_THREADS", "1")
    bar = tqdm(total=len(episodes), desc=desc or f"eval {policy_name(policy)}", disable=not progress)
    start = time.perf_counter()
    was_training = getattr(policy, "training", False)
    try:
        if workers == 1:
            records, trajectories = _evaluate_here(policy, backbones, runner_kwargs, groups, episodes, seeds, bar)
        else:
            task = {"policy": policy_spec(policy), "backbones": backbones_spec(backbones), "runner": runner_kwargs,
                    "episodes": episodes, "seeds": seeds}
            records, trajectories = _run_workers(workers, groups, task, bar)
    finally:
        bar.close()
        shutil.rmtree(tmp, ignore_errors=True)
        if was_training:
            policy.train()
    seconds = time.perf_counter() - start
    ordered = [trajectories[i] for i in range(len(episodes))] if labels is not None else []
    return [records[i] for i in range(len(episodes))], ordered, seconds


def check_decoding(decoding: str, temperature: float, stop_threshold: float = 0.0, stop_gate: float = 0.0
                   ) -> None:
    """One-line refusal of an unknown decoding, a temperature that is not a positive finite number or a stop
    threshold or stop gate outside [0, 1)."""
    if decoding not in DECODINGS:
        raise EvaluationError(f"decoding must be one of {', '.join(DECODINGS)}, got {decoding!r}")
    if not (math.isfinite(float(temperature)) and float(temperature) > 0):
        raise EvaluationError(f"temperature must be > 0, got {temperature}")
    if not 0.0 <= float(stop_threshold) < 1.0:
        raise EvaluationError(f"stop threshold must be in [0, 1), got {stop_threshold}")
    if not 0.0 <= float(stop_gate) < 1.0:
        raise EvaluationError(f"stop gate must be in [0, 1), got {stop_gate}")


def check_stop_gate(policy: RolloutPolicy, stop_gate: float) -> None:
    """A stop gate needs the policy's goal detector (goal cues); one line for a policy without one."""
    if stop_gate > 0 and getattr(getattr(policy, "encoder", None), "goal_detector", None) is None:
        raise EvaluationError(f"a stop gate needs a policy with goal cues (its goal detector decides); "
                              f"{policy_name(policy)} has none")


def _evaluate_here(policy, backbones, runner_kwargs, groups, episodes, seeds, bar
                   ) -> tuple[dict[int, EpisodeRecord], dict[int, TensorDict]]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the kernels the workers use, so that workers=1 and workers=N agree
    if hasattr(policy, "eval"):
        policy.eval()
    records: dict[int, EpisodeRecord] = {}
    trajectories: dict[int, TensorDict] = {}
    runner = EpisodeRunner(policy, backbones, **runner_kwargs)

    def emit(i: int, record: EpisodeRecord, trajectory: TensorDict | None) -> None:
        records[i] = record
        if trajectory is not None:
            trajectories[i] = trajectory
        bar.update(1)

    try:
        _run_groups(runner, groups, episodes, seeds, emit)
    finally:
        runner.close()
        torch.set_num_threads(threads)
    return records, trajectories


def _check_compatible(policy: RolloutPolicy, backbones, max_steps: int) -> None:
    if not getattr(policy, "needs_features", True):
        return
    if backbones is None:
        raise EvaluationError(f"policy {policy_name(policy)!r} needs frozen backbones (got None)")
    config = getattr(policy, "config", None)
    for key, got in (("rgb_dim", backbones.rgb_dim), ("depth_dim", backbones.depth_dim)):
        want = getattr(config, key, got)
        if want != got:
            raise EvaluationError(f"policy expects {key} {want}, but the backbones give {got}")
    trained_on = getattr(policy, "backbones_id", None)
    if trained_on is not None:
        from agents.feature_cache import backbone_id

        if backbone_id(backbones) != trained_on:
            raise EvaluationError(f"policy was trained on backbones {trained_on}, not on these "
                                  f"({backbone_id(backbones)}); pass the --backbones it was trained with")
    max_len = getattr(getattr(policy, "decoder", None), "max_len", None)
    if max_len is not None and max_steps > max_len:
        raise EvaluationError(f"max_steps {max_steps} exceeds the decoder's max_len {max_len}")


def save_result(path: str | Path, result: EvalResult) -> Path:
    """Write `result.to_json()` atomically."""
    from cnav_sapien.fileio import atomic_write_bytes

    atomic_write_bytes(path, (json.dumps(result.to_json(), indent=1) + "\n").encode())
    return Path(path)


def run_evaluation(*, checkpoint: str | Path | None = None, baseline: str | None = None, arch: str | None = None,
                   backbones_dir: str | Path | None = None, baseline_kwargs: Mapping[str, Any] | None = None,
                   out: str | Path | None = None, **eval_kwargs: Any) -> EvalResult:
    """What `scripts/evaluate_policy.py` does: load a policy checkpoint (checked against `arch` when given)
    with its backbones (`backbones_dir`, default the shipped ones), or build a baseline, evaluate it with
    `evaluate_policy(**eval_kwargs)` and write the JSON to `out` when given."""
    if (checkpoint is None) == (baseline is None):
        raise EvaluationError("give exactly one of --checkpoint PATH or --baseline NAME")
    if checkpoint is not None:
        from agents.backbones import load_backbones
        from agents.bc import load_policy
        from agents.pretrain import default_backbones
        from agents.registry import check_arch

        policy = load_policy(checkpoint, None if arch is None else check_arch(arch))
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

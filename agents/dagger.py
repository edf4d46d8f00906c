"""DAgger for the navigation policies: the policy's own states, labelled by the env's privileged expert.

Why: behaviour cloning only ever sees states on the expert's paths. Fed their own demonstrations the policies
get four of five steps right but say `stop` too early somewhere in a third of the trajectories, and in
closed loop they reproduce only 15-25 % of their own training episodes (README, "Quality bar (issue 5)"):
errors compound off the demonstrated states, where no label exists. DAgger (Ross, Gordon & Bagnell 2011)
rolls the current policy out in the *train* houses, records at every visited state what the expert would do
(the env's `expert_action`: the shortest-path or the searching expert, both replan from any pose), and
trains on the demonstrations plus every labelled on-policy state collected so far. With `rollout_preset` the
rollouts go to train houses that no demonstration visited (`rollout_train_episodes`: new layouts, not the
demonstrations' houses once more).

Acting while collecting (`OnPolicyLabels.executed`): the policy's greedy action, except
- with probability `beta` the expert's (the DAgger mixture; drawn per (episode seed, step), so the same in
  any grouping or number of workers; `beta = 0`, the default, is pure on-policy);
- where the policy says `stop` and the expert would not (a false stop, the main failure), the expert's action
  is executed instead (`continue_on_false_stop`), so the episode goes on and the states after the mistake get
  labels too; that step's label is the expert's move, which teaches not to stop there.
An episode ends when `stop` is executed (policy and expert agree, or the mixture chose the expert's stop) or
after `max_steps` actions.

Data: the rollout already computes every policy input (frozen-backbone features, pose, previous action,
BEV map), so the recorded steps become a feature cache directly (`agents.feature_cache.write_feature_cache`,
label in `action`), with no re-rendering and no raw frames on disk. Trajectory ids are
`ON_POLICY_ID + round * ROUND_STRIDE + episode index`, apart from the demonstrations' ids.

Rounds (`run_dagger`): round r collects with the policy of round r-1 (round 0: the given checkpoint), then
trains that policy further (warm start, `epochs` over demonstrations + rounds 1..r) and evaluates it on the
chosen houses (validation by default: settings are chosen there, never on the eval houses). Every round
leaves `round_<r>/{on_policy/, policy.pt, result.json}`, `done.json` written last; a rerun resumes at the
first unfinished round, and a folder made with another configuration is refused.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from cnav_sapien.constants import STOP
from cnav_sapien.episodes import Episode, get_episodes, house_seeds
from cnav_sapien.expert import EXPERTS
from cnav_sapien.fileio import atomic_write_bytes
from cnav_sapien.presets import get_preset
from cnav_sapien.splits import check_split, check_stage, stage_categories

from .bc import load_policy, save_policy, train_bc
from .config import DataOptions, DecodingOptions, EvalOptions, TrainOptions
from .evaluation import evaluate_policy
from .evaluation.api import Rollout, rollout_episodes
from .evaluation.episodes import UNSEEN_HOUSE_RANGES
from .evaluation.records import EvalResult, format_outcomes, outcome_counts
from .evaluation.rollout import check_compatible, check_decoding, check_stop_gate
from .feature_cache import FeatureCache, backbone_id, write_feature_cache
from .stage_data import FeatureStageData
from .training import bc_batch_size, learning_rate, load_backbones_for, stage_data_config, stage_features

ON_POLICY_ID = 100_000_000
ROUND_STRIDE = 1_000_000
CACHE_DROP_KEYS = ("policy_action",)  # recorded for the statistics, not a training input


class DaggerError(ValueError):
    """Bad DAgger arguments or a run folder of another configuration; one line."""


@dataclass(frozen=True)
class OnPolicyLabels:
    """How actions are executed while on-policy states are recorded (see the module docstring)."""

    beta: float = 0.0
    """probability of executing the expert's action instead of the policy's at a step"""
    continue_on_false_stop: bool = True
    """execute the expert's action where the policy says stop and the expert does not"""

    def __post_init__(self) -> None:
        if not 0.0 <= float(self.beta) <= 1.0:
            raise DaggerError(f"beta must be in [0, 1] (got {self.beta})")

    def executed(self, episode_seed: int, step: int, policy_action: int, expert_action: int) -> int:
        """The action the env executes at `step` of the episode seeded `episode_seed`."""
        if self.beta > 0 and np.random.default_rng([episode_seed & 0x7FFF_FFFF_FFFF_FFFF, step]).random() < self.beta:
            return expert_action
        if self.continue_on_false_stop and policy_action == STOP and expert_action != STOP:
            return expert_action
        return policy_action


def spread_episodes(episodes: Sequence[Episode], per_category: int | None) -> list[Episode]:
    """At most `per_category` episodes of each goal category, evenly spaced through the (house-sorted) list so
    that every house keeps some; None: all of them. Order is kept."""
    if per_category is None:
        return list(episodes)
    if per_category < 1:
        raise DaggerError(f"episodes per category must be >= 1 (got {per_category})")
    by_category: dict[str, list[int]] = {}
    for i, e in enumerate(episodes):
        by_category.setdefault(e.goal_category, []).append(i)
    keep: set[int] = set()
    for positions in by_category.values():
        n = len(positions)
        take = min(per_category, n)
        keep.update(positions[int(k * n / take)] for k in range(take))
    return [e for i, e in enumerate(episodes) if i in keep]


def on_policy_pieces(trajectories: Sequence[TensorDict], round_index: int) -> list[TensorDict]:
    """The recorded trajectories as feature-cache pieces: `traj_id` and `category` added, statistics keys
    dropped (the keys and dtypes of a demonstration cache, so both train in one batch)."""
    pieces = []
    for i, traj in enumerate(trajectories):
        n = traj.shape[0]
        td = traj.exclude(*CACHE_DROP_KEYS).clone()
        td["category"] = td["objectgoal"].clone()
        td["traj_id"] = torch.full((n,), ON_POLICY_ID + round_index * ROUND_STRIDE + i, dtype=torch.long)
        pieces.append(td)
    return pieces


def on_policy_stats(records, trajectories: Sequence[TensorDict]) -> dict:
    """What the collection did: the rollouts' SR (with the interventions above: not a benchmark number), the
    labelled steps, how often the policy's action differed from the expert's label, and the false stops
    that the expert overrode."""
    steps = sum(int(t.shape[0]) for t in trajectories)
    disagree = sum(int((t["policy_action"] != t["action"]).sum()) for t in trajectories)
    false_stops = sum(int(((t["policy_action"] == STOP) & (t["action"] != STOP)).sum()) for t in trajectories)
    return {"episodes": len(records), "success": int(sum(r.success for r in records)),
            "sr": 100.0 * float(np.mean([r.success for r in records])) if records else 0.0,
            "steps": steps, "disagreement": disagree / max(steps, 1), "false_stops_overridden": false_stops,
            "episodes_with_false_stop": sum(int(((t["policy_action"] == STOP) & (t["action"] != STOP)).any())
                                            for t in trajectories)}


def collect_on_policy(policy, backbones, episodes: Sequence[Episode], *, split: str, preset: str,
                      labels: OnPolicyLabels, expert: str, max_steps: int, workers: int = 1, seed: int = 0,
                      library: str | None = None, image_size: int | None = None, batch_envs: int = 4,
                      progress: bool = True, desc: str = "dagger", recolor_objects: float = 0.0) -> Rollout:
    """Roll `policy` out (greedy) on train-house `episodes`, recording every step's inputs with the expert's
    label (a `Rollout`: episode records, trajectories in episode order, seconds, timing). Same rollout code as
    evaluation. `recolor_objects`: each object of the houses gets random part colours with this probability."""
    check_compatible(policy, backbones, max_steps)  # rollout_episodes puts the policy in eval mode itself
    return rollout_episodes(policy, backbones, episodes, split=split, preset=preset, workers=workers,
                            max_steps=max_steps, seed=seed, library=library, progress=progress,
                            image_size=int(image_size or get_preset(preset).image_size), batch_envs=batch_envs,
                            house_range="train", labels=labels, expert=expert, desc=desc,
                            recolor_objects=recolor_objects)


# ---------------------------------------------------------------------------------------------- rounds
@dataclass
class _DaggerCore:
    checkpoint: str = "policy.pt"
    """behaviour-cloned policy to start from (scripts/train_policy.py writes one)"""
    stage: int = 1
    """stage whose train houses are rolled out in and whose demonstrations are trained on"""
    rounds: int = 1
    """DAgger rounds (each: collect with the current policy, train, evaluate)"""
    seed: int = 0
    """seed of training and of the beta mixture"""
    out: str = "runs/dagger"
    """run folder (config.json, round_<r>/...); rerunning it resumes"""


@dataclass
class DaggerConfig(DecodingOptions, EvalOptions, TrainOptions, DataOptions, _DaggerCore):
    """One DAgger run on one stage, starting from a behaviour-cloned checkpoint (`scripts/dagger.py`).
    `backbones` must be the folder the checkpoint was trained on. The decoding options apply to each round's
    evaluation only (collection rolls the policy out greedily, as DAgger's labels are for its own argmax)."""

    epochs: int = 5
    """epochs over demonstrations + all labelled states, per round, from the previous round's weights (may
    change when a folder is extended: it applies to the rounds still to run, each round records its own)"""
    beta: float = 0.0
    """probability of executing the expert's action at a step while collecting (0: pure on-policy)"""
    continue_on_false_stop: bool = True
    """while collecting, execute the expert's action where the policy stops and the expert would not"""
    episodes_per_category: int | None = None
    """train episodes rolled out per category and round, spread over the houses (None: all)"""
    max_steps: int | None = None
    """actions per collected episode at most (None: the preset's evaluation limit)"""
    eval_house_range: str = "val"
    """val (validation houses: for choosing settings), val_unseen (validation houses with the eval houses'
    furniture models) or eval (unseen eval houses: the benchmark)"""
    rollout_preset: str | None = None
    """roll out in the train houses of this preset that --preset's demonstrations never visited (e.g.
    small_x3 beside small: its 240 further train houses), training still on --preset's demonstrations;
    None: in --preset's own train houses"""
    rollout_recolor: float = 0.0
    """probability that an object of the rollout houses gets random part colours (seeded per house and
    object): domain randomisation of the on-policy states, so that the policy cannot lean on the colours of
    the few train furniture models; 0: the houses as the demonstrations saw them"""

    def identity(self) -> dict:
        """What a resumed folder must share (worker counts, the output folder, the number of rounds and the
        epochs may differ: a finished run is extended by asking for more rounds, trained as long as asked; each
        round's result.json records its epochs, a round without the key those of the folder's config.json)."""
        return {k: v for k, v in asdict(self).items()
                if k not in ("collect_workers", "eval_workers", "torch_threads", "out", "rounds", "epochs")}


def _check(cfg: DaggerConfig) -> None:
    check_split(cfg.split)
    check_stage(cfg.stage)
    get_preset(cfg.preset)
    if cfg.demo_expert not in EXPERTS:
        raise DaggerError(f"unknown expert {cfg.demo_expert!r} (expected one of: {', '.join(EXPERTS)})")
    if cfg.rounds < 1 or cfg.epochs < 1:
        raise DaggerError(f"rounds and epochs must be >= 1 (got {cfg.rounds}, {cfg.epochs})")
    if cfg.max_steps is not None and cfg.max_steps < 1:
        raise DaggerError(f"max_steps must be >= 1 (got {cfg.max_steps})")
    if cfg.eval_house_range not in UNSEEN_HOUSE_RANGES:
        raise DaggerError(f"eval_house_range must be one of {', '.join(UNSEEN_HOUSE_RANGES)} "
                          f"(got {cfg.eval_house_range!r})")
    OnPolicyLabels(cfg.beta, cfg.continue_on_false_stop)
    if not 0.0 <= float(cfg.rollout_recolor) <= 1.0:
        raise DaggerError(f"rollout_recolor must be in [0, 1] (got {cfg.rollout_recolor})")
    check_decoding(cfg.decoding_options())
    if cfg.rollout_preset is not None:
        own, other = get_preset(cfg.preset), get_preset(cfg.rollout_preset)
        if (other.house, other.image_size, other.library) != (own.house, own.image_size, own.library):
            raise DaggerError(f"rollout preset {other.name!r} builds other houses or images than {own.name!r}; "
                              "choose one with the same house config, image size and library")
        if other.train_houses <= own.train_houses:
            raise DaggerError(f"rollout preset {other.name!r} has no train houses beyond {own.name!r}'s "
                              f"{own.train_houses}; choose a larger one (e.g. small_x3 for small)")


def rollout_train_episodes(cfg: DaggerConfig) -> list[Episode]:
    """The train episodes each round rolls the policy out on, spread to `episodes_per_category`.

    Why `rollout_preset`: rounds in the houses of the demonstrations stop helping after two (round 3 on
    `small` lowers val SR while its loss falls: it learns those 120 houses); rounds in houses that no
    demonstration visited add states of new layouts instead (docs/experiments/2026-12-18-efficientnet-stage1.md).
    House seeds depend on the house's index only, so `small_x3`'s first 120 train houses are `small`'s and
    are left out."""
    if cfg.rollout_preset is None:
        episodes = get_episodes(cfg.split, cfg.stage, "train", cfg.preset, library=cfg.library)
    else:
        seen = set(house_seeds(get_preset(cfg.preset), "train"))
        episodes = [e for e in get_episodes(cfg.split, cfg.stage, "train", cfg.rollout_preset, library=cfg.library)
                    if e.house_seed not in seen]
    return spread_episodes(episodes, cfg.episodes_per_category)


def _prepare_dir(cfg: DaggerConfig) -> Path:
    out = Path(cfg.out)
    config_path = out / "config.json"
    if config_path.exists():
        try:
            stored = json.loads(config_path.read_text())
        except json.JSONDecodeError:
            raise DaggerError(f"{config_path} is corrupt; choose another --out") from None
        # folders from before the decoding options or rollout_recolor
        stored = {**DecodingOptions().decoding_kwargs(), "rollout_recolor": 0.0, **stored}
        ident = cfg.identity()
        if {k: stored.get(k) for k in ident} != ident:  # a folder written before `rounds` left the identity has it
            diff = next(k for k in ident if stored.get(k) != ident[k])
            raise DaggerError(f"{out} holds a DAgger run with {diff}={stored.get(diff)!r}, not "
                              f"{ident[diff]!r}; choose another --out")
    elif out.exists() and any(out.iterdir()):
        raise DaggerError(f"{out} holds something else (no config.json); choose another --out")
    else:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(config_path, json.dumps(cfg.identity(), indent=1).encode())
    return out


def run_dagger(cfg: DaggerConfig, *, progress: bool = True) -> dict:
    """Run (or resume) `cfg.rounds` DAgger rounds; returns {"rounds": [per-round summary, ...], ...}."""
    _check(cfg)
    preset = get_preset(cfg.preset)
    policy = load_policy(cfg.checkpoint)  # first: a bad checkpoint is one line before any work
    check_stop_gate(policy, cfg.decoding_options())
    out = _prepare_dir(cfg)
    torch.set_num_threads(cfg.torch_threads)
    run_cfg = stage_data_config(cfg, arch=policy.arch)
    backbones = load_backbones_for(run_cfg)
    max_steps = cfg.max_steps or preset.eval_max_steps
    eval_max_steps = cfg.eval_max_steps or preset.eval_max_steps
    check_compatible(policy, backbones, max(max_steps, eval_max_steps))  # before any data work
    demos = stage_features(run_cfg, cfg.stage, backbones)
    with_bev = policy.arch == "bev"
    labels = OnPolicyLabels(cfg.beta, cfg.continue_on_false_stop)
    episodes = rollout_train_episodes(cfg)
    batch_size = bc_batch_size(cfg)
    eval_kwargs = dict(split=cfg.split, preset=cfg.preset, categories=list(stage_categories(cfg.split, cfg.stage)),
                       workers=cfg.eval_workers, max_steps=eval_max_steps, seed=cfg.seed, library=cfg.library,
                       episodes_limit=cfg.eval_episodes_per_category, progress=progress,
                       house_range=cfg.eval_house_range,
                       decoding_options=cfg.decoding_options())
    rounds, caches = [], []
    for r in range(1, cfg.rounds + 1):
        round_dir = out / f"round_{r}"
        if (round_dir / "done.json").exists():  # resume: this round's data and policy are final
            caches.append(FeatureCache(round_dir / "on_policy"))
            policy = load_policy(round_dir / "policy.pt", policy.arch)
            rounds.append(json.loads((round_dir / "result.json").read_text()))
            continue
        cache_dir = round_dir / "on_policy"
        if (cache_dir / "index.json").exists():  # collected before an interruption during training
            stats = json.loads((round_dir / "collection.json").read_text())
        else:
            records, trajectories, seconds, _ = collect_on_policy(
                policy, backbones, episodes, split=cfg.split, preset=cfg.preset, labels=labels,
                expert=cfg.demo_expert, max_steps=max_steps, workers=cfg.collect_workers, seed=cfg.seed + r,
                library=cfg.library, progress=progress, desc=f"dagger round {r}: collect",
                recolor_objects=cfg.rollout_recolor)
            stats = {**on_policy_stats(records, trajectories), "seconds": round(seconds, 1)}
            write_feature_cache(on_policy_pieces(trajectories, r), cache_dir,
                                backbone=backbone_id(backbones), with_bev=with_bev,
                                source={"dagger_round": r, "checkpoint": str(cfg.checkpoint)})
            atomic_write_bytes(round_dir / "collection.json", json.dumps(stats, indent=1).encode())
        caches.append(FeatureCache(cache_dir))
        data = FeatureStageData(demos.cache, with_bev=with_bev, seed=cfg.seed + 100 * r,
                                length_buckets=cfg.length_buckets, extra=caches)
        steps = cfg.epochs * len(data.batches(batch_size))
        torch.manual_seed(cfg.seed + r)
        log = train_bc(policy, lambda data=data: data.batches(batch_size), steps=steps, lr=learning_rate(run_cfg),
                       progress=progress)
        policy.eval()
        save_policy(round_dir / "policy.pt", policy, backbones_id=backbone_id(backbones))
        result = evaluate_policy(policy, backbones, **eval_kwargs)
        summary = {"round": r, "collection": stats, "epochs": cfg.epochs, "train_steps": steps,
                   "train_seconds": round(log["seconds"], 1),
                   "train_frames": data.frames(), "train_trajectories": len(data),
                   "train_final": {k: v for k, v in log["final"].items() if k != "lr"},
                   "train_final_mean": log["final_mean"],
                   "evaluation": result.to_json()}
        atomic_write_bytes(round_dir / "result.json", json.dumps(summary, indent=1).encode())
        atomic_write_bytes(round_dir / "done.json", b"{}")
        rounds.append(summary)
    return {"config": asdict(cfg), "arch": policy.arch, "rounds": rounds}


def format_dagger_table(summary: dict) -> str:
    """One row per round: collection (rollout SR with interventions, labelled steps, disagreement, false stops
    overridden) and the evaluation of the round's policy."""
    rows = summary["rounds"]
    if not rows:
        return "no rounds"
    houses = rows[0]["evaluation"]["house_range"]
    lines = [f"DAgger, {summary['arch']} on {summary['config']['split']}/{summary['config']['preset']} stage "
             f"{summary['config']['stage']} (evaluated in {houses} houses)",
             f"{'round':>5} {'rollout SR':>10} {'labelled':>9} {'disagree':>9} {'stops overridden':>17} "
             f"{'train frames':>13} {'SR':>6} {'SPL':>6} {'SoftSPL':>8}"]
    for row in rows:
        c, e = row["collection"], row["evaluation"]
        lines.append(f"{row['round']:>5} {c['sr']:>10.1f} {c['steps']:>9} {100 * c['disagreement']:>8.1f}% "
                     f"{c['false_stops_overridden']:>17} {row['train_frames']:>13} {e['sr']:>6.1f} {e['spl']:>6.1f} "
                     f"{e['soft_spl']:>8.1f}")
    last = EvalResult.from_json(rows[-1]["evaluation"])
    lines.append(f"last round: {format_outcomes(outcome_counts(last.episodes))}")
    return "\n".join(lines)

"""Collect expert demonstrations with torchrl collectors into per-stage replay buffers (see `store.py`).

For each requested stage, every episode of `get_episodes(split, stage, "train", preset)` (the preset's
`demos_per_category` per category, in train houses) is played once by `ExpertPolicy`, which acts with the
env's privileged `expert_action` (optionally DART noise). Successful trajectories are kept; failures are
recorded in the manifest and reported.

Why one collector for all pending stages: every SAPIEN process pays about 10 s of lavapipe shader
compilation on its first frame, far more than a `tiny` stage takes to collect. The pending episodes of all
stages go into one episode file, sorted by house (fewest scene rebuilds); worker w's env starts at the
first episode of its contiguous block (`set_seed`) and plays on from there, so blocks, balanced by
estimated length, partition the episodes deterministically. A worker that finishes its block runs into the
next one; those repeats are dropped (first arrival wins; trajectories are deterministic, so every copy is
the same). Noise is drawn from a generator seeded by (seed, stage, episode index, step), so trajectories do
not depend on the number of workers, on the partition, or on resuming.
"""

from __future__ import annotations

import gc
import hashlib
import json
import os
import tempfile
import time
from collections.abc import Sequence
from functools import partial
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.envs import EnvBase
from torchrl.weight_update import NoWeightSyncScheme
from tqdm import tqdm

from ..constants import MOVE_FORWARD, NAV, STOP, TURN_LEFT, TURN_RIGHT
from ..episodes import Episode, content_version, get_episodes, save_episodes
from ..expert import EXPERTS
from ..fileio import directory_lock
from ..presets import PresetError, get_preset
from ..splits import NUM_STAGES, SplitError, check_split, check_stage
from ..torchrl_env import INFO_KEYS, make_torchrl_env
from ..versions import package_versions
from .store import DEMOS_VERSION, NEXT_KEYS, DemoError, StageStore, check_preset_dir, demos_root, preset_dir, stage_dir

NOISE_ACTIONS = (MOVE_FORWARD, TURN_LEFT, TURN_RIGHT)
STAGE_KEY = 1_000_000  # stable episode key = stage * STAGE_KEY + index in the stage's episode list


class ExpertPolicy(TensorDictModuleBase):
    """Acts with the env's `expert_action`; with probability `noise` (never on `stop`) a random movement
    action instead (DART). The env's expert replans from wherever the agent ends up.

    `episode_keys[i]` is a stable id of the env's episode i, so the noise of an episode is the same in any
    episode file; without it the env's episode index is used.

    Examples:
        >>> from tensordict import TensorDict
        >>> import torch
        >>> td = TensorDict(expert_action=torch.tensor([1]), episode_index=torch.tensor([0]), step=torch.tensor([0]))
        >>> int(ExpertPolicy()(td)["action"])
        1
    """

    in_keys = ["expert_action", "episode_index", "step"]
    out_keys = ["action"]

    def __init__(self, noise: float = 0.0, seed: int = 0, episode_keys: Sequence[int] | None = None):
        super().__init__()
        self.noise, self.seed = float(noise), int(seed)
        self.episode_keys = None if episode_keys is None else [int(k) for k in episode_keys]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict["expert_action"][..., 0].clone()
        if self.noise > 0:
            flat = action.reshape(-1)
            episodes = tensordict["episode_index"].reshape(-1).tolist()
            steps = tensordict["step"].reshape(-1).tolist()
            for i, (episode, step) in enumerate(zip(episodes, steps, strict=True)):
                key = episode if self.episode_keys is None else self.episode_keys[episode]
                rng = np.random.default_rng([self.seed, key, step])
                if int(flat[i]) != STOP and rng.random() < self.noise:
                    flat[i] = NOISE_ACTIONS[int(rng.integers(len(NOISE_ACTIONS)))]
        tensordict.set("action", action)
        return tensordict


DEMO_SEED = 0
"""The seed of every run's demonstrations (the DART noise and the env's): one set per split, preset and expert,
whatever the training seed. Why fixed: the benchmark's seeds are *training* seeds (issue 21: eval episodes and
demonstrations fixed across seeds), so that seed-to-seed differences are training noise, and so that a run of
any seed finds the demonstrations and feature caches another run built. Before, the first run to need a stage
collected it with its own training seed, so which demonstrations a grid trained on depended on the order its
runs started."""


def _collection_env(env_kwargs: dict, seed: int) -> EnvBase:
    """A worker's env: one torch thread (lavapipe threads come from LP_NUM_THREADS); objects alive after
    start-up are frozen out of the garbage collector, whose full pass ManiSkill runs on every scene rebuild."""
    torch.set_num_threads(1)
    env = make_torchrl_env(seed=seed, **env_kwargs)
    gc.freeze()
    return env


def partition(lengths: Sequence[float], workers: int) -> list[int]:
    """First index of each of `workers` contiguous, non-empty blocks of about equal total `lengths`."""
    n = len(lengths)
    if not 1 <= workers <= n:
        raise DemoError(f"cannot split {n} episodes over {workers} workers")
    before = np.concatenate([[0.0], np.cumsum(lengths)])[:-1]
    total = float(np.sum(lengths))
    starts = [0]
    for w in range(1, workers):
        i = int(np.searchsorted(before, total * w / workers))
        starts.append(min(max(i, starts[-1] + 1), n - (workers - w)))
    return starts


def estimated_length(episode: Episode) -> float:
    return episode.geodesic_distance / NAV.forward_step_m + 8.0


def episodes_digest(episodes: Sequence[Episode]) -> str:
    return hashlib.sha256(json.dumps([e.to_json() for e in episodes], sort_keys=True).encode()).hexdigest()


def demo_content_version() -> dict:
    """What the recorded trajectories depend on beyond the collection arguments: the houses and episodes
    (`content_version`) and the expert that acted in them; stages recorded under other versions are refused."""
    from ..expert import EXPERT_VERSION

    return {**content_version(), "expert": EXPERT_VERSION}


def code_version() -> dict:
    return {"demos": DEMOS_VERSION, **package_versions(("cnav-sapien", "torchrl", "mani-skill", "sapien"))}


def check_collect_args(split: str, preset: str, stages: Sequence[int], workers: int, noise: float,
                       expert: str = "shortest") -> tuple[int, ...]:
    try:
        check_split(split)
        get_preset(preset)
        stages = tuple(check_stage(s) for s in stages)
    except (SplitError, PresetError) as e:
        raise DemoError(str(e)) from None
    if not stages:
        raise DemoError(f"no stages given (expected some of: {', '.join(map(str, range(1, NUM_STAGES + 1)))})")
    if len(set(stages)) != len(stages):
        raise DemoError(f"stage listed twice in {list(stages)}")
    if not isinstance(workers, int) or workers < 1:
        raise DemoError(f"workers must be an integer >= 1 (got {workers!r})")
    if not 0.0 <= noise < 1.0:
        raise DemoError(f"noise must be in [0, 1) (got {noise!r})")
    if expert not in EXPERTS:
        raise DemoError(f"unknown expert {expert!r} (expected one of: {', '.join(EXPERTS)})")
    return stages


def _record(traj: TensorDictBase, stage: int, index: int, episode: Episode) -> tuple[TensorDict | None, dict]:
    """The stored trajectory (None when the expert failed) and the episode's result for the manifest."""
    n = traj.shape[0]
    last = traj["next"][-1]
    result = dict(episode_index=index, episode_id=episode.episode_id, success=bool(last["success"]),
                  spl=float(last["spl"]), steps=n, distance_to_goal=round(float(last["distance_to_goal"]), 4),
                  truncated=bool(last["truncated"]))
    if not result["success"]:
        return None, result
    t = traj["step"][:, 0]
    if not torch.equal(t, torch.arange(n)):
        raise DemoError(f"trajectory of {episode.episode_id} is not whole (steps {int(t[0])} .. {int(t[-1])})")
    ids = dict(traj_id=torch.full((n,), -1), t=t, scene_id=traj["scene_id"][:, 0],
               episode_index=torch.full((n,), index), category=traj["objectgoal"][:, 0],
               stage=torch.full((n,), stage))
    observations = traj.exclude(*INFO_KEYS, *NEXT_KEYS, "action", "collector", "next")
    record = TensorDict({**observations, "action": traj["action"], **ids,
                         "next": TensorDict({k: traj["next", k] for k in NEXT_KEYS}, [n])}, [n])
    return record, result


def _make_collector(env_kwargs: dict, starts: list[int], policy: ExpertPolicy, frames_per_batch: int):
    """`Collector` for one worker (env in this process), else `MultiSyncCollector` (one env per process);
    both yield one complete trajectory at a time (`trajs_per_batch=1`, `traj_format="cat"`)."""
    makers = [partial(_collection_env, env_kwargs, s) for s in starts]
    common = dict(total_frames=-1, trajs_per_batch=1, traj_format="cat", trust_policy=True, use_buffers=True,
                  auto_register_policy_transforms=False)
    if len(makers) == 1:
        return Collector(makers[0], policy, frames_per_batch=frames_per_batch, **common)
    return MultiSyncCollector(makers, policy, frames_per_batch=frames_per_batch * len(makers), cat_results=-1,
                              num_threads=1, num_sub_threads=1, weight_sync_schemes={"policy": NoWeightSyncScheme()},
                              **common)


def _collect(plan: list[tuple[int, int, Episode]], stores: dict[int, StageStore], env_kwargs: dict, *,
             workers: int, seed: int, noise: float, chunk_frames: int, frames_per_batch: int, progress: bool,
             stop_after_chunks: int | None, desc: str) -> dict:
    """Play every planned (stage, index, episode) once; returns timing counts."""
    remaining = {s: sum(p[0] == s for p in plan) for s in stores}
    workers = min(workers, len(plan))
    starts = partition([estimated_length(p[2]) for p in plan], workers)
    policy = ExpertPolicy(noise, seed, [stage * STAGE_KEY + index for stage, index, _ in plan])
    seen: set[int] = set()
    frames = repeats = chunks = 0
    t0 = time.perf_counter()
    t_first = t_last = None
    frames_after_first = 0
    threads = torch.get_num_threads()
    with tempfile.TemporaryDirectory(prefix="cnav-collect-") as tmp:
        episodes_path = Path(tmp) / "episodes.json"
        save_episodes(episodes_path, [p[2] for p in plan])
        os.environ.setdefault("LP_NUM_THREADS", "1")
        torch.set_num_threads(1)
        collector = bar = None
        try:
            collector = _make_collector({**env_kwargs, "episodes_path": str(episodes_path)}, starts, policy,
                                        frames_per_batch)
            bar = tqdm(total=len(plan), unit="traj", desc=desc, disable=not progress, dynamic_ncols=True)
            for traj in collector:
                now = time.perf_counter()
                file_index = int(traj["episode_index"][0, 0])
                if file_index in seen:
                    repeats += traj.shape[0]
                    continue
                seen.add(file_index)
                stage, index, episode = plan[file_index]
                stores[stage].add(*_record(traj, stage, index, episode))
                remaining[stage] -= 1
                frames += traj.shape[0]
                if t_first is None:
                    t_first = now
                else:
                    frames_after_first += traj.shape[0]
                t_last = now
                if stores[stage].buffered_frames >= chunk_frames or remaining[stage] == 0:
                    chunks += stores[stage].flush()
                bar.update(1)
                if now - t_first > 1.0:
                    bar.set_postfix({"frames": frames, "frames/s": f"{frames_after_first / (now - t_first):.0f}"},
                                    refresh=False)
                if len(seen) == len(plan) or (stop_after_chunks is not None and chunks >= stop_after_chunks):
                    break
        except KeyboardInterrupt:
            for store in stores.values():
                store.flush()
            raise
        finally:
            if bar is not None:
                bar.close()
            if collector is not None:
                collector.shutdown()
            torch.set_num_threads(threads)
            gc.unfreeze()
    wall = time.perf_counter() - t0
    steady = frames_after_first / (t_last - t_first) if t_first is not None and t_last > t_first else None
    return dict(workers=workers, trajectories=len(seen), frames=frames, repeated_frames=repeats, wall_s=round(wall, 2),
                startup_s=round(t_first - t0, 2) if t_first is not None else None,
                frames_per_s=round(steady, 1) if steady else None, interrupted=len(seen) < len(plan))


def collect_demos(split: str, preset: str, stages: Sequence[int] = (1, 2, 3, 4), out_dir: str | Path | None = None,
                  *, workers: int = 1, seed: int = DEMO_SEED, noise: float | None = None, library: str | None = None,
                  image_size: int | None = None, chunk_frames: int = 1024, frames_per_batch: int = 32,
                  progress: bool = True, stop_after_chunks: int | None = None, write_stats: bool = True,
                  expert: str = "shortest") -> dict:
    """Collect (or finish) the expert demonstrations of `stages` under `<out_dir>/<split>/<preset>/`.

    `expert` picks who acts (`cnav_sapien.expert.EXPERTS`): the shortest-path expert, or `search`, which
    looks for the goal room by room first; `out_dir` defaults to `demos_root(None, expert)`.

    Complete stages with the same arguments are skipped; partial ones are finished (only episodes missing
    from their manifest are played); a stage directory collected with other arguments, or holding
    anything else, raises `DemoError`. Trajectories are committed in chunks of about `chunk_frames` frames.
    `stop_after_chunks` returns after that many chunks, leaving stages partial (tests, time-boxed runs).
    Returns a summary: per-stage counts and the collection's timing (`frames_per_s` excludes start-up).

    Examples:
        >>> from cnav_sapien.demos import collect_demos, load_stage
        >>> summary = collect_demos("hm3d", "tiny", stages=(1,), workers=1)
        >>> summary["stages"][1]["status"], load_stage("hm3d", "tiny", 1).num_trajectories
        ('complete', 12)
    """
    stages = check_collect_args(split, preset, stages, workers, 0.0 if noise is None else noise, expert)
    p = get_preset(preset)
    noise = p.demo_noise if noise is None else noise  # None: the preset's DART noise
    library = library or p.library
    image_size = int(image_size or p.image_size)
    if chunk_frames < 1 or frames_per_batch < 1:
        raise DemoError(f"chunk_frames and frames_per_batch must be >= 1 (got {chunk_frames}, {frames_per_batch})")
    root = demos_root(out_dir, expert)
    directory = preset_dir(split, preset, root)
    check_preset_dir(directory)
    # one collector per folder at a time: a second run (e.g. another method's stage runner) waits, then finds
    # the stages complete and skips them, instead of both writing chunks under the same names
    with directory_lock(directory, waiting=f"waiting for another process collecting demonstrations in {directory}"):
        return _collect_stages(split, preset, stages, root, workers=workers, seed=seed, noise=noise, library=library,
                               image_size=image_size, chunk_frames=chunk_frames, frames_per_batch=frames_per_batch,
                               progress=progress, stop_after_chunks=stop_after_chunks, write_stats=write_stats,
                               expert=expert)


def _collect_stages(split: str, preset: str, stages: tuple[int, ...], root: Path, *, workers: int, seed: int,
                    noise: float, library: str, image_size: int, chunk_frames: int, frames_per_batch: int,
                    progress: bool, stop_after_chunks: int | None, write_stats: bool, expert: str) -> dict:
    """`collect_demos` once its arguments are checked and it holds the folder's lock."""
    stores: dict[int, StageStore] = {}
    plan: list[tuple[int, int, Episode]] = []
    for stage in stages:
        episodes = get_episodes(split, stage, "train", preset, library=library)
        arguments = dict(split=split, preset=preset, stage=stage, seed=seed, noise=noise, library=library,
                         image_size=image_size, episodes_sha256=episodes_digest(episodes),
                         content_version=demo_content_version(),
                         # the default expert leaves no trace, so stages collected before the option still fit
                         **({} if expert == "shortest" else {"expert": expert}))
        store = StageStore.open(stage_dir(split, preset, stage, root), arguments, code_version(), len(episodes))
        stores[stage] = store
        if not store.complete:
            done = store.done_episodes()
            plan += [(stage, i, e) for i, e in enumerate(episodes) if i not in done]
    plan.sort(key=lambda p: (p[2].house_seed, p[0], p[1]))
    summary: dict = dict(split=split, preset=preset, root=str(root), seed=seed, noise=noise, library=library,
                         expert=expert)
    if plan:
        env_kwargs = dict(split=split, preset=preset, house_range="train", library=library, image_size=image_size,
                          expert=expert)
        desc = f"{split}/{preset} stages {','.join(str(s) for s in stages if not stores[s].complete)}"
        summary["collection"] = _collect(plan, stores, env_kwargs, workers=workers, seed=seed, noise=noise,
                                         chunk_frames=chunk_frames, frames_per_batch=frames_per_batch,
                                         progress=progress, stop_after_chunks=stop_after_chunks, desc=desc)
    summary["stages"] = {}
    for stage, store in stores.items():
        skipped = store.complete and not any(p[0] == stage for p in plan)
        if not store.complete and len(store.done_episodes()) == store.manifest["episodes"]:
            store.finalize()
        results = store.manifest["results"].values()
        failed = sorted(r["episode_id"] for r in results if not r["success"])
        summary["stages"][stage] = dict(
            status="skipped" if skipped else store.manifest["status"], directory=str(store.directory),
            episodes=store.manifest["episodes"], attempted=len(results), failed=failed,
            trajectories=store.manifest.get("buffer", {}).get("trajectories"),
            frames=store.manifest.get("buffer", {}).get("frames"))
    if write_stats:
        from .stats import write_stats as _write_stats

        summary["stats"] = str(_write_stats(split, preset, root))
    return summary


def collect_stage(split: str, preset: str, stage: int, out_dir: str | Path | None = None, workers: int = 1,
                  seed: int = DEMO_SEED, noise: float | None = None, **kwargs) -> dict:
    """`collect_demos` for one stage."""
    return collect_demos(split, preset, (stage,), out_dir, workers=workers, seed=seed, noise=noise, **kwargs)

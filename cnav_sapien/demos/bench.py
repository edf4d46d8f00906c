"""Benchmark of demonstration collection: frames/s with 1 and 2 workers vs the raw SAPIEN render rate.

The raw rate renders exactly the frames the collection rendered: the head camera is moved to every pose of
every collected trajectory (recovered from its gps / compass / tilt and the episode's start) and the env's
own render path runs (`update_render`, `take_picture`, read colour and depth), timed without the pose
setting. Why the same poses: render cost depends on the view (a wall is cheaper than a furnished room), so a
static camera would not measure the same work. The collection rates are `collect_demos`' steady rates
(start-up excluded) on the same episodes, written to a temporary directory; the raw rate is measured in
this process between the collections. `ratio` = best collection rate / raw rate (medians).
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import gymnasium as gym
import numpy as np

from ..constants import ENV_ID
from ..episodes import Episode, get_episodes
from ..presets import get_preset
from .collect import check_collect_args, collect_demos
from .store import DemoError, DemoStage, open_stage, stage_dir


def trajectory_poses(demos: DemoStage, episodes: Sequence[Episode]) -> list[tuple[int, np.ndarray]]:
    """(episode index, house-frame poses [T, 4] = x, y, yaw, tilt) of every stored trajectory."""
    out = []
    for traj in demos.iter_trajectories():
        e = episodes[int(traj["episode_index"][0])]
        gps, compass, tilt = traj["gps"].numpy(), traj["compass"][:, 0].numpy(), traj["tilt"][:, 0].numpy()
        c, s = math.cos(e.start_yaw), math.sin(e.start_yaw)
        x = e.start_x + c * gps[:, 0] - s * gps[:, 1]
        y = e.start_y + s * gps[:, 0] + c * gps[:, 1]
        out.append((int(traj["episode_index"][0]), np.stack([x, y, e.start_yaw + compass, tilt], axis=1)))
    return out


def raw_render_rate_on_poses(env: gym.Env, trajectories: Sequence[tuple[int, np.ndarray]]) -> float:
    """Frames/s of the env's render path alone (update_render, culled take_picture, colour + depth read) at the
    poses (`cnav_sapien.bench.raw_render_rate` per trajectory, in the trajectory's house)."""
    from ..bench import raw_render_rate

    frames, seconds = 0, 0.0
    for index, poses in trajectories:
        if len(poses) == 0:
            continue
        env.reset(options={"episode_index": index})  # loads the episode's house
        seconds += len(poses) / raw_render_rate(env, len(poses), poses=poses)
        frames += len(poses)
    return frames / seconds


def bench_collect(split: str = "hm3d", preset: str = "tiny", stages: Sequence[int] = (1, 2, 3, 4),
                  workers: Sequence[int] = (1, 2), library: str | None = None, repeats: int = 2) -> dict:
    """Collection frames/s for each worker count and the raw render rate of the same camera, houses and views.

    Order: raw, then `repeats` rounds of (collect with each worker count, raw); each collection's ratio uses
    the mean of the raw rates measured just before and after it, so slow drifts of the machine's load
    cancel. Reported rates are medians."""
    import cnav_sapien  # noqa: F401  (registers the env)

    stages = check_collect_args(split, preset, stages, max(workers), 0.0)
    if repeats < 1:
        raise DemoError(f"repeats must be >= 1 (got {repeats})")
    os.environ.setdefault("LP_NUM_THREADS", "1")
    library = library or get_preset(preset).library
    episodes = {s: get_episodes(split, s, "train", preset, library=library) for s in stages}
    offsets = dict(zip(stages, np.cumsum([0] + [len(episodes[s]) for s in stages[:-1]]).tolist(), strict=True))
    env = gym.make(ENV_ID, split=split, preset=preset, house_range="train", stages=list(stages),
                   library=library)
    load = [os.getloadavg()[0]]
    runs: dict[int, list[dict]] = {w: [] for w in workers}
    with tempfile.TemporaryDirectory(prefix="cnav-bench-") as tmp:

        def collect(w: int, name: str) -> dict:
            t = time.perf_counter()
            summary = collect_demos(split, preset, stages, Path(tmp) / name, workers=w, library=library,
                                    progress=False, write_stats=False)
            load.append(os.getloadavg()[0])
            return dict(summary["collection"], total_s=round(time.perf_counter() - t, 2))

        first = collect(workers[0], "poses")  # the views to render; also a sample of workers[0]
        poses = [(offsets[s] + i, p) for s in stages for i, p in
                 trajectory_poses(open_stage(stage_dir(split, preset, s, Path(tmp) / "poses")), episodes[s])]
        raw = [raw_render_rate_on_poses(env, poses)]
        runs[workers[0]].append(dict(first, raw_per_s=raw[0]))
        for r in range(repeats):
            for w in workers:
                if r == 0 and w == workers[0]:
                    continue
                run = collect(w, f"run_{r}_{w}")
                raw.append(raw_render_rate_on_poses(env, poses))
                runs[w].append(dict(run, raw_per_s=(raw[-2] + raw[-1]) / 2))
    env.close()
    raw_rate = float(np.median(raw))
    rates = {w: float(np.median([r["frames_per_s"] for r in rs])) for w, rs in runs.items()}
    result = {f"frames_per_s_{w}_worker{'s' if w > 1 else ''}": round(rates[w], 1) for w in workers}
    result.update(
        raw_render_per_s=round(raw_rate, 1), ratio=round(max(rates.values()) / raw_rate, 3),
        **{f"ratio_{w}_worker{'s' if w > 1 else ''}": round(float(np.median([r["frames_per_s"] / r["raw_per_s"]
                                                                           for r in rs])), 3)
           for w, rs in runs.items()},
        raw_render_per_s_samples=[round(v, 1) for v in raw],
        runs={str(w): [{k: v for k, v in r.items() if k != "raw_per_s"} for r in rs] for w, rs in runs.items()},
        split=split, preset=preset, stages=list(stages), library=library,
        episodes=sum(len(e) for e in episodes.values()), image_size=get_preset(preset).image_size,
        lp_num_threads=os.environ.get("LP_NUM_THREADS"), cpu_count=os.cpu_count(),
        load_average=[round(v, 2) for v in load],
    )
    return result

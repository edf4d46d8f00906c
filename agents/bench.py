"""Encoder speed next to the renderer's: frames/s of a frozen backbone vs raw SAPIEN frames/s, one process.

Why in one process and interleaved: the machine is shared and lavapipe's speed depends on the scene, so the
ratio encoder / render (target >= 0.6 on one thread for the default backbone) is what carries between runs;
each is the median of `repeats` interleaved timings.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch


def encode_rate(backbones, rgb: torch.Tensor, depth: torch.Tensor, *, repeats: int = 3) -> float:
    """Median frames/s of `backbones.encode_frames` on the batch (after one warm-up pass)."""
    backbones.encode_frames(rgb[:8], depth[:8])
    rates = []
    for _ in range(repeats):
        t = time.perf_counter()
        backbones.encode_frames(rgb, depth)
        rates.append(len(rgb) / (time.perf_counter() - t))
    return float(np.median(rates))


def efficientnet_variant(backbones, runtime: str, memory_format: torch.memory_format = torch.channels_last):
    """A copy of EfficientNet backbones running with `runtime` ("onnxruntime" / "torch") and, for torch,
    `memory_format` (channels-first is what the default avoids), or None for other kinds."""
    import copy

    if not hasattr(backbones.rgb, "use_runtime"):
        return None
    other = copy.deepcopy(backbones)
    other.rgb.use_runtime(runtime).use_memory_format(memory_format)
    return other


def bench_encoders(named_backbones: dict, *, frames: int = 128, threads: tuple[int, ...] = (1, 2),
                   repeats: int = 3, preset: str = "tiny") -> dict:
    """Render `frames` frames of an eval house (random walk), then per backbone and torch thread count
    `repeats` interleaved pairs (raw render rate of the same camera, encode rate of the frames); returns
    {"raw_render_per_s": median, "<name>": {"threads_<n>": median fps, "ratio_1_thread": median of the
    one-thread pairs' encode / render}, ...} (backbones given as None are skipped)."""
    import gymnasium as gym

    import cnav_sapien  # noqa: F401  (registers the env)
    from cnav_sapien.bench import raw_render_rate
    from cnav_sapien.constants import ENV_ID

    env = gym.make(ENV_ID, preset=preset, house_range="eval", stages=[1])
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    rgb, depth = [], []
    while len(rgb) < frames:
        obs, _, term, trunc, _ = env.step(int(rng.integers(1, 6)))
        rgb.append(obs["rgb"][0].clone())
        depth.append(obs["depth"][0].clone())
        if bool(term) or bool(trunc):
            obs, _ = env.reset()
    rgb, depth = torch.stack(rgb), torch.stack(depth).float()
    before = torch.get_num_threads()
    raws: list[float] = []
    out: dict = {"frames": frames, "image_size": list(rgb.shape[1:3])}
    try:
        for name, backbones in named_backbones.items():
            if backbones is None:
                continue
            entry, ratios = {}, []
            for n in threads:
                torch.set_num_threads(n)
                rates = []
                for _ in range(repeats):
                    raw = raw_render_rate(env, 30)
                    rate = encode_rate(backbones, rgb, depth, repeats=1)
                    raws.append(raw)
                    rates.append(rate)
                    if n == 1:
                        ratios.append(rate / raw)
                entry[f"threads_{n}"] = round(float(np.median(rates)), 1)
            if ratios:
                entry["ratio_1_thread"] = round(float(np.median(ratios)), 3)
            out[name] = entry
    finally:
        torch.set_num_threads(before)
        env.close()
    out["raw_render_per_s"] = round(float(np.median(raws)), 1)
    return out


def bench_closed_loop(policy, backbones, *, split: str = "hm3d", preset: str = "tiny", episodes: int = 8,
                      max_steps: int = 100, batch_envs: int = 4, render_steps: int = 30) -> dict:
    """Closed-loop evaluation speed of `policy` in one process (one torch thread, as evaluation workers run)
    on the first `episodes` stage-1 eval episodes, its time per phase (`EpisodeRunner.timing`), and the raw
    render + encode rate of the same process and house: `ratio` = closed-loop steps/s over
    1 / (1 / render + 1 / encode), the most a loop that renders and encodes every step could reach (target >=
    0.8: the rest of the loop costs at most a quarter)."""
    import tempfile
    from pathlib import Path

    from cnav_sapien.bench import raw_render_rate
    from cnav_sapien.episodes import save_episodes
    from cnav_sapien.presets import get_preset
    from cnav_sapien.splits import stage_categories

    from .evaluation.episodes import episode_seed, eval_episodes
    from .evaluation.rollout import TIMING_PHASES, EpisodeRunner

    chosen = eval_episodes(split, preset, [1], list(stage_categories(split, 1)), episodes_limit=None)[:episodes]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="cnav-bench-") as tmp:
        path = Path(tmp) / "episodes.json"
        save_episodes(path, chosen)
        runner = EpisodeRunner(policy, backbones, episodes_path=str(path), image_size=get_preset(preset).image_size,
                               preset=preset, split=split, library=None, batch_envs=min(batch_envs, len(chosen)),
                               max_steps=max_steps)
        try:
            if hasattr(policy, "eval"):
                policy.eval()
            for start in range(0, len(chosen), batch_envs):
                group = list(range(start, min(start + batch_envs, len(chosen))))
                runner.run_group(group, [chosen[i] for i in group], [episode_seed(0, chosen[i].episode_id)
                                                                     for i in group])
            timing = dict(runner.timing)
            env = runner.envs[0]
            raw = raw_render_rate(env, render_steps)
            rng = np.random.default_rng(0)
            rgb, depth = [], []
            for _ in range(64):
                obs, _, term, trunc, _ = env.step(int(rng.integers(1, 4)))
                rgb.append(obs["rgb"][0].clone())
                depth.append(obs["depth"][0].clone())
                if bool(term) or bool(trunc):
                    env.reset(options={"episode_index": 0})
            encode = encode_rate(backbones, torch.stack(rgb), torch.stack(depth).float()) if backbones is not None \
                else float("inf")
        finally:
            runner.close()
            torch.set_num_threads(threads)
    steps, total = timing.get("steps", 0.0), timing.get("total", 0.0)
    loop = steps / total if total else 0.0
    bound = 1.0 / (1.0 / raw + 1.0 / encode)
    return {"episodes": len(chosen), "steps": int(steps), "seconds": round(total, 2),
            "closed_loop_steps_per_s": round(loop, 1), "raw_render_per_s": round(raw, 1),
            "encode_per_s": round(encode, 1) if math.isfinite(encode) else None,
            "render_encode_per_s": round(bound, 1), "ratio": round(loop / bound, 3),
            "timing_s": {k: round(timing.get(k, 0.0), 2) for k in (*TIMING_PHASES, "other")},
            "timing_share": {k: round(timing.get(k, 0.0) / total, 3) if total else 0.0
                             for k in (*TIMING_PHASES, "other")}}

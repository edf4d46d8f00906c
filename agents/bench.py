"""Encoder speed next to the renderer's: frames/s of a frozen backbone vs raw SAPIEN frames/s, one process.

Why in one process and interleaved: the machine is shared and lavapipe's speed depends on the scene, so the
ratio encoder / render (target >= 0.6 on one thread for the default backbone) is what carries between runs;
each is the median of `repeats` interleaved timings.
"""

from __future__ import annotations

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

    env = gym.make("CNavObjectNav-v1", preset=preset, house_range="eval", stages=[1])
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

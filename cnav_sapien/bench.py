"""Benchmarks of the simulator: env steps vs the raw SAPIEN render loop of the same scene and camera, and
the raw loop with and without frustum culling.

Why both in one process: the ratio env / raw isolates the env's own overhead (motion, collision checks,
metrics, observation packing) from the renderer's speed, which depends on the machine.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch

from .constants import ENV_ID
from .envs.culling import FrustumCuller
from .libraries import get_library
from .scenes.spec import SceneSpec


def faces_in_scene(spec: SceneSpec) -> int:
    """Triangles the renderer draws: furniture models plus 12 per box of the shell (floors, walls, ceiling)."""
    library = get_library(spec.library)
    boxes = len(spec.rooms) + len(spec.walls) + 1
    return 12 * boxes + sum(library.info(o.model_id).faces for o in spec.objects)


def raw_render_rate(env, steps: int, *, culled: bool = True, poses: Sequence[np.ndarray] | None = None) -> float:
    """Frames/s of update_render + take_picture + reading colour and depth on the env's own camera; `culled`
    (default) leaves out the furniture outside the view as the env does (`cnav_sapien.envs.culling`), so the
    env / raw ratio measures the env's own overhead and not the culling's gain. With `poses` ((x, y, yaw,
    tilt) each, e.g. those `env_step_rate` visited) one frame per pose, the robot moved there untimed: with
    culling a frame's cost depends on the view, so env and raw must be timed on the same views."""
    base = env.unwrapped
    sapien_scene = base.scene.sub_scenes[0]
    camera = base._sensors["head"].camera._render_cameras[0]
    names = ["Color", "PositionSegmentation"]
    culler = base._culler if culled else FrustumCuller([])

    def picture() -> None:
        sapien_scene.update_render()
        with culler.culled_for(camera):
            camera.take_picture()
        for n in names:
            camera.get_picture(n)

    for _ in range(5):
        picture()
    if poses is None:
        t = time.perf_counter()
        for _ in range(steps):
            picture()
        return steps / (time.perf_counter() - t)
    seconds = 0.0
    for pose in poses:
        base.agent.robot.set_qpos(torch.as_tensor(pose, dtype=torch.float32)[None])
        t = time.perf_counter()
        picture()
        seconds += time.perf_counter() - t
    return len(poses) / seconds


def env_step_rate(env, steps: int, seed: int = 0, poses: list | None = None) -> float:
    """Env steps/s with random movement actions (never `stop`); the poses visited are appended to `poses`."""
    rng = np.random.default_rng(seed)
    for _ in range(5):
        env.step(int(rng.integers(1, 6)))
    t = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(int(rng.integers(1, 6)))  # never `stop`: keep the episode going
        if poses is not None:
            poses.append(np.array(env.unwrapped.agent_pose))
        if bool(term) or bool(trunc):
            env.reset()
    return steps / (time.perf_counter() - t)


def bench_env(image_size: int = 128, steps: int = 50, preset: str = "tiny", library: str = "sh3d",
              repeats: int = 12) -> dict:
    """Env steps/s with random actions and raw render frames/s (culled and not) at the poses the env visited,
    timed in `repeats` interleaved rounds of `steps` each; the ratio and the culling's gain are medians of the
    rounds' ratios, so load from other processes cancels out."""
    import cnav_sapien  # noqa: F401  (registers the env)

    env = gym.make(ENV_ID, preset=preset, house_range="eval", stages=[1], image_size=image_size,
                   library=library)
    env.reset(seed=0)
    env_rates, raw_rates, unculled_rates = [], [], []
    for k in range(repeats):
        poses: list = []
        env_rates.append(env_step_rate(env, steps, seed=k, poses=poses))
        raw_rates.append(raw_render_rate(env, steps, poses=poses))
        unculled_rates.append(raw_render_rate(env, steps, culled=False, poses=poses))
    ratios = [e / r for e, r in zip(env_rates, raw_rates, strict=True)]
    gains = [r / u for r, u in zip(raw_rates, unculled_rates, strict=True)]
    spec = env.unwrapped.house.spec
    result = {
        "env_steps_per_s": round(float(np.median(env_rates)), 1),
        "raw_render_per_s": round(float(np.median(raw_rates)), 1),
        "ratio": round(float(np.median(ratios)), 3),
        "raw_render_unculled_per_s": round(float(np.median(unculled_rates)), 1),
        "culling_speedup": round(float(np.median(gains)), 3),
        "resolution": [image_size, image_size],
        "faces_in_scene": faces_in_scene(spec),
        "objects_in_scene": len(spec.objects),
        "house_seed": spec.seed,
        "library": library,
        "lp_num_threads": os.environ.get("LP_NUM_THREADS"),
        "cpu_count": os.cpu_count(),
    }
    env.close()
    return result

"""Labelled frames rendered in *pretraining* houses, for pretraining the default visual backbones.

Why: CLIP weights cannot be downloaded here, so the project pretrains small RGB and depth backbones itself,
on houses whose seeds neither training nor evaluation use (`splits.HOUSE_SEED_RANGES["pretrain"]`).
Frames come from noisy shortest-path walks (DART-style noise 0.3, so views are varied) toward goals of all
21 categories; each frame is labelled, per goal-candidate category, with whether it is visible (segmentation,
at least `min_pixels`), the distance to its nearest visible instance (median depth of that instance's pixels;
NaN if none) and in which of `columns` vertical image bands it appears (bearing).
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from .constants import CATEGORY_IDS, ENV_ID, NAV, NUM_CATEGORIES
from .episodes import Episode, generate_episodes, save_episodes
from .presets import get_preset


def pretrain_episodes(preset: str, per_category: int, seed: int = 0, houses: int | None = None,
                      house_range: str = "pretrain") -> list[Episode]:
    """Episodes toward every category present in the preset's pretraining houses (`houses`: that many
    instead of the preset's `pretrain_houses`), or in the houses of another `house_range` (the backbone probe
    labels frames of "val" and "eval" houses the same way)."""
    from dataclasses import replace

    p = get_preset(preset)
    if houses is not None:
        if houses < 1:
            raise ValueError(f"houses must be >= 1 (got {houses})")
        p = replace(p, pretrain_houses=int(houses))
    episodes = [e for stage in range(1, 5)
                for e in generate_episodes("mp3d", stage, house_range, p, per_category, seed=seed, library=p.library,
                                           skip_missing=True)]
    return sorted(episodes, key=lambda e: (e.house_seed, e.episode_id))


def render_pretrain_frames(preset: str, frames: int, *, per_category: int | None = None, every: int = 2,
                           noise: float = 0.3, seed: int = 0, min_pixels: int = 80, columns: int = 4,
                           houses: int | None = None, recolor: float = 0.0, house_range: str = "pretrain",
                           progress: bool = True) -> dict[str, torch.Tensor]:
    """`frames` labelled frames: {"rgb" uint8 [N,H,W,3], "depth" float16 [N,H,W,1], "visible" bool [N,21],
    "distance" float32 [N,21] (NaN where not visible), "columns" bool [N,21,columns], "house_seed" int64 [N],
    "recolor" float32 [N] (the houses' `recolor_objects` probability: objects with random part colours)}.
    A category appears in a band when at least `min_pixels / columns` of its pixels lie there. Episodes (sorted
    by house, so houses are built once per pass) number about `frames / 15` unless `per_category` is given, so
    the frames come from every pretraining house. `house_range`: render in those houses instead (e.g. "val",
    "eval" for `agents.probe`)."""
    from .assets import data_root

    p = get_preset(preset)
    if per_category is None:
        per_category = max(3, round(frames / (NUM_CATEGORIES * 20)))
    episodes = pretrain_episodes(preset, per_category, seed, houses, house_range)
    name = f"{preset}_episodes.json" if house_range == "pretrain" else f"{preset}_{house_range}_episodes.json"
    path = data_root() / "pretrain" / name
    save_episodes(path, episodes)
    env = gym.make(ENV_ID, preset=preset, house_range=house_range, episodes_path=str(path),
                   expert_observation=True, library=p.library, recolor_objects=recolor)
    base = env.unwrapped
    rng = np.random.default_rng(seed)
    out = {k: [] for k in ("rgb", "depth", "visible", "distance", "columns", "house_seed")}
    bar = tqdm(total=frames, desc=f"{house_range} frames", disable=not progress)
    index = 0
    while len(out["rgb"]) < frames:
        obs, _ = env.reset(options={"episode_index": index % len(episodes)})
        index += 1
        for t in range(NAV.max_episode_steps):
            if t % every == 0:
                nearest = np.full(NUM_CATEGORIES, math.inf, dtype=np.float32)
                bands = np.zeros((NUM_CATEGORIES, columns), dtype=bool)
                for obj_id, (_, depth, per_band) in base.visible_object_columns(min_pixels, columns).items():
                    obj = base.house.spec.objects[obj_id]
                    if obj.is_goal_candidate:
                        c = CATEGORY_IDS[obj.category]
                        nearest[c] = min(nearest[c], depth)
                        bands[c] |= per_band >= min_pixels / columns
                visible = np.isfinite(nearest)
                out["rgb"].append(obs["rgb"][0].numpy().copy())
                out["depth"].append(obs["depth"][0].numpy().astype(np.float16))
                out["visible"].append(visible)
                out["distance"].append(np.where(visible, nearest, np.nan).astype(np.float32))
                out["columns"].append(bands)
                out["house_seed"].append(base.episode.house_seed)
                bar.update(1)
                if len(out["rgb"]) >= frames:
                    break
            action = int(obs["expert_action"][0, 0])
            if action != 0 and rng.random() < noise:
                action = int(rng.choice([1, 2, 3, 4, 5]))
            obs, _, term, trunc, _ = env.step(action)
            if bool(term) or bool(trunc):
                break
    bar.close()
    env.close()
    return {
        "rgb": torch.from_numpy(np.stack(out["rgb"])), "depth": torch.from_numpy(np.stack(out["depth"])),
        "visible": torch.from_numpy(np.stack(out["visible"])),
        "distance": torch.from_numpy(np.stack(out["distance"])),
        "columns": torch.from_numpy(np.stack(out["columns"])),
        "house_seed": torch.tensor(out["house_seed"], dtype=torch.int64),
        "recolor": torch.full((len(out["rgb"]),), float(recolor), dtype=torch.float32),
    }

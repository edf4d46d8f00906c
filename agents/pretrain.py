"""Build the default frozen backbones: render labelled frames in pretraining houses, pretrain, save.

`python scripts/pretrain_backbones.py` runs `build_default_backbones`; its output in `assets/backbones/`
(weights + manifest with sha256, config and the house seeds of the data) is what `default_backbones()`
loads. Rebuilding with the same arguments on the same software gives the same frames (seeded) and, up to
floating-point non-determinism of CPU kernels, the same weights.
"""

from __future__ import annotations

import time
from pathlib import Path

import torch
from torch.utils.data import Dataset

from cnav_sapien.assets import repo_root

from .backbones import FRAME_KEYS, FrozenBackbones, SmallBackboneConfig, load_backbones, pretrain_backbones

SMALL_BACKBONES_DIR = repo_root() / "assets" / "backbones"
"""the project's small CNNs (RGB and depth), pretrained on rendered frames"""
EFFICIENTNET_BACKBONES_DIR = repo_root() / "assets" / "backbones_efficientnet"
"""ImageNet EfficientNet-Lite0 for RGB (weights from its PyPI package) with the small depth CNN"""
DEFAULT_BACKBONES_DIR = EFFICIENTNET_BACKBONES_DIR
"""what `--backbones` defaults to: EfficientNet-Lite0 (RGB) + the small depth CNN, chosen by the probe (eval-house
AUROC 0.803 vs 0.737) and stage-1 SR (docs/experiments/2026-12-18-efficientnet-stage1.md); the small CNNs stay
selectable with `--backbones assets/backbones`"""


class FrameDataset(Dataset):
    """(rgb, depth, visible, distance, columns) items over the tensors of `render_pretrain_frames`."""

    def __init__(self, frames: dict[str, torch.Tensor]):
        self.frames = frames

    def __len__(self) -> int:
        return len(self.frames["rgb"])

    def __getitem__(self, i: int):
        f = self.frames
        return f["rgb"][i], f["depth"][i].float(), f["visible"][i], f["distance"][i], f["columns"][i]


def split_by_house(data: dict[str, torch.Tensor], val_houses: int) -> tuple[dict, dict]:
    """(train, validation) frames: the last `val_houses` house seeds are held out for validation."""
    seeds = sorted({int(s) for s in data["house_seed"]})
    if not 0 <= val_houses < len(seeds):
        raise ValueError(f"val_houses must be in [0, {len(seeds) - 1}] for {len(seeds)} houses, got {val_houses}")
    held = torch.isin(data["house_seed"], torch.tensor(seeds[len(seeds) - val_houses:], dtype=torch.int64))
    return {k: v[~held] for k, v in data.items()}, {k: v[held] for k, v in data.items()}


def _cache_matches_houses(house_seed: torch.Tensor, preset: str, houses: int | None) -> bool:
    """Cached frames come from the requested pretraining houses: only those, and at least half of them (the
    frame budget can run out before the last houses: the shipped 14,000 frames cover 19 of 24)."""
    from cnav_sapien.presets import get_preset
    from cnav_sapien.splits import house_seed as seed_of

    n = houses if houses is not None else get_preset(preset).pretrain_houses
    wanted = {seed_of("pretrain", i) for i in range(n)}
    cached = {int(s) for s in house_seed}
    return cached <= wanted and len(cached) >= 0.5 * len(wanted)


def load_or_render_frames(preset: str, frames: int, *, seed: int = 0, frames_cache: Path | None = None,
                          houses: int | None = None, recolor: float = 0.0) -> dict[str, torch.Tensor]:
    """`frames` labelled frames of the preset's pretraining houses: from `frames_cache` when it holds at least
    that many frames of the same label set, houses and `recolor` probability, else rendered (and written to
    the cache). Caches written before `recolor` existed count as `recolor` 0."""
    from cnav_sapien.pretrain_frames import render_pretrain_frames

    if not 0.0 <= float(recolor) <= 1.0:
        raise ValueError(f"recolor {recolor} outside 0 .. 1")
    data = None
    if frames_cache is not None and Path(frames_cache).exists():
        data = torch.load(frames_cache, weights_only=True)
        if set(data) < {*FRAME_KEYS, "house_seed"} or len(data["rgb"]) < frames:  # older label set or fewer frames
            print(f"{frames_cache}: stale frames cache (other labels or fewer than {frames} frames); re-rendering")
            data = None
        elif not _cache_matches_houses(data["house_seed"][:frames], preset, houses):
            print(f"{frames_cache}: frames of other pretraining houses; re-rendering")
            data = None
        elif not torch.all(data.get("recolor", torch.zeros(len(data["rgb"])))[:frames] == float(recolor)):
            print(f"{frames_cache}: frames rendered with another --recolor; re-rendering")
            data = None
        else:
            data = {k: v[:frames] for k, v in data.items()}
    if data is None:
        data = render_pretrain_frames(preset, frames, seed=seed, houses=houses, recolor=recolor)
        if frames_cache is not None:
            Path(frames_cache).parent.mkdir(parents=True, exist_ok=True)
            torch.save(data, frames_cache)
    return data


def build_default_backbones(preset: str = "small", frames: int = 14000, epochs: int = 8, seed: int = 0,
                            out_dir: Path = SMALL_BACKBONES_DIR, frames_cache: Path | None = None,
                            augment: bool = False, val_houses: int = 0, houses: int | None = None,
                            recolor: float = 0.0) -> dict:
    """Render (or reuse) labelled frames of the preset's pretraining houses, pretrain on all but the last
    `val_houses` houses, validate on those, save to `out_dir`; returns the summary. `houses`: render from
    that many pretraining houses instead of the preset's `pretrain_houses` (a cache from other houses is
    re-rendered). `recolor`: the probability that an object of those houses gets random part colours
    (recorded in the manifest's ``pretrain`` entry)."""
    t0 = time.perf_counter()
    data = load_or_render_frames(preset, frames, seed=seed, frames_cache=frames_cache, houses=houses,
                                 recolor=recolor)
    render_s = time.perf_counter() - t0
    train, val = split_by_house(data, val_houses)
    seeds = sorted({int(s) for s in train["house_seed"]})
    _, summary = pretrain_backbones(FrameDataset(train), config=SmallBackboneConfig(), epochs=epochs, seed=seed,
                                    data_seeds=seeds, out_dir=out_dir, augment=augment,
                                    val_dataset=FrameDataset(val) if val_houses else None,
                                    extra_summary={"recolor": float(recolor)})
    train_s = time.perf_counter() - t0 - render_s
    summary.update({"render_seconds": round(render_s, 1), "train_seconds": round(train_s, 1),
                    "visible_rate": data["visible"].float().mean(0).tolist(), "preset": preset,
                    "val_house_seeds": sorted({int(s) for s in val["house_seed"]})})
    return summary


def build_goal_detector(backbones_dir: Path = DEFAULT_BACKBONES_DIR, *, preset: str = "small", frames: int = 14000,
                        seed: int = 0, frames_cache: Path | None = None, val_houses: int = 0, epochs: int = 40,
                        save: bool = True, recolor: float = 0.0) -> dict:
    """Fit the goal detector (`agents.goal_cues`) on the frozen features of the backbones in `backbones_dir`
    over labelled pretraining frames (all but the last `val_houses` houses; held-out metrics on those) and,
    with `save`, write it beside the backbones. `recolor` as for `build_default_backbones` (fit the detector
    on the frames its backbones saw). Returns the fit summary."""
    from .goal_cues import fit_goal_detector, save_goal_detector

    t0 = time.perf_counter()
    data = load_or_render_frames(preset, frames, seed=seed, frames_cache=frames_cache, recolor=recolor)
    render_s = time.perf_counter() - t0
    train, val = split_by_house(data, val_houses)
    backbones = load_backbones(backbones_dir)
    detector, summary = fit_goal_detector(backbones, train, epochs=epochs, seed=seed,
                                          val_frames=val if val_houses else None)
    seeds = sorted({int(s) for s in train["house_seed"]})
    summary.update({"preset": preset, "frames": len(train["rgb"]), "recolor": float(recolor),
                    "render_seconds": round(render_s, 1),
                    "fit_seconds": round(time.perf_counter() - t0 - render_s, 1),
                    "val_house_seeds": sorted({int(s) for s in val["house_seed"]})})
    if save:
        save_goal_detector(backbones_dir, detector, data_seeds=seeds, fit=summary)
    return summary


def build_efficientnet_backbones(out_dir: Path = EFFICIENTNET_BACKBONES_DIR, *, layer: int = 15,
                                 pool_grid: tuple[int, int] = (1, 1), image_size: int = 128,
                                 depth_from: Path = SMALL_BACKBONES_DIR) -> dict:
    """Write a backbones folder: EfficientNet-Lite0's map after `layer` blocks pooled to `pool_grid` for RGB,
    the pretrained small depth CNN of `depth_from` for depth (nothing is trained). Returns its manifest."""
    import json

    from .backbones import EfficientNetConfig, efficientnet_backbones, read_manifest, save_backbones

    depth = load_backbones(depth_from).depth
    config = EfficientNetConfig(layer=layer, pool_grid=tuple(pool_grid), image_size=image_size)
    source = read_manifest(depth_from)
    save_backbones(out_dir, efficientnet_backbones(depth, config), data_seeds=source.get("data_seeds", ()),
                   pretrain={"depth_from": str(Path(depth_from).name), "depth_sha256": source["sha256"]})
    return json.loads((Path(out_dir) / "manifest.json").read_text())


def default_backbones(device: str | torch.device = "cpu") -> FrozenBackbones:
    """The shipped pretrained backbones (hash-checked); see README for how to rebuild them."""
    return load_backbones(DEFAULT_BACKBONES_DIR, device=device)

"""Frozen-backbone features of a demonstration stage, computed once and kept on disk as a memmap.

Why: the backbones are frozen (as in the paper), so behaviour-cloning epochs need not re-render or
re-encode frames; every epoch, arch and continual method reads the same cached `rgb_feat` / `depth_feat`.
The cache is keyed by the backbones' sha256, so features of other weights are never mixed in, and it is
written to a temporary folder and renamed, so an interrupted build never leaves a cache that loads.

Layout of a cache folder: `frames/` (a TensorDict memmap of all frames, trajectories back to back: the
policy batch keys `rgb_feat`, `depth_feat`, `gps`, `compass`, `tilt`, `prev_action`, `objectgoal`,
`action` (the BC target: the expert's action where the demos record it, so that DART-noise demonstrations
teach the correction, not the injected random move; `prev_action` stays the action actually taken), plus
`traj_id`, `step`, `category`; `bev_map` [2, S, S] float16 when built with bev maps) and
`index.json` (per trajectory: start, length, traj_id, category; the backbone id; the source's manifest).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tqdm import tqdm

from .backbones import FrozenBackbones
from .bev_map import bev_maps

CACHE_FORMAT = "cnav-feature-cache-v1"
STEP_KEYS = ("gps", "compass", "tilt", "prev_action", "objectgoal", "action", "step")


class FeatureCacheError(ValueError):
    pass


def backbone_id(backbones: FrozenBackbones) -> str:
    """A short id of the backbones: sha256 of their layout (`config`) and state dict.

    Why the layout too: EfficientNet backbones that differ only in layer or pooling share their weights but
    give features of other sizes and meanings; keyed on the weights alone they would share a feature cache.
    """
    import hashlib

    h = hashlib.sha256()
    h.update(json.dumps(backbones.config, sort_keys=True, default=str).encode())
    for k, v in sorted(backbones.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return f"{backbones.kind}-{h.hexdigest()[:12]}"


def _trajectory_features(traj: TensorDict, backbones: FrozenBackbones, with_bev: bool) -> TensorDict:
    rgb = traj["rgb"]
    depth = traj["depth"].float()
    with torch.no_grad():
        rgb_feat, depth_feat = backbones.encode_frames(rgb, depth)
    n = rgb.shape[0]
    out = {"rgb_feat": rgb_feat.float(), "depth_feat": depth_feat.float()}
    for key in STEP_KEYS:
        # the demo store names the step index `t` (one of its ID_KEYS)
        source = "t" if key == "step" and "step" not in traj.keys() and "t" in traj.keys() else key
        v = traj[source] if source in traj.keys() else torch.zeros(n, 1)
        if v.ndim > 1 and v.shape[-1] == 1 and key not in ("gps",):
            v = v[..., 0]
        out[key] = v.long() if key in ("prev_action", "objectgoal", "action", "step") else v.float()
    if "expert_action" in traj.keys():
        out["action"] = traj["expert_action"].reshape(n).long()
    out["compass"] = out["compass"][..., None]
    out["tilt"] = out["tilt"][..., None]
    out["category"] = out["objectgoal"].clone()
    if with_bev:
        maps = bev_maps(depth, out["gps"], out["compass"][..., 0], out["tilt"][..., 0])
        out["bev_map"] = maps.to(torch.float16)
    return TensorDict(out, batch_size=[n])


def build_feature_cache(trajectories: Iterable[TensorDict], backbones: FrozenBackbones, out_dir: Path, *,
                        with_bev: bool = True, source: dict | None = None, total: int | None = None) -> Path:
    """Encode every trajectory (TensorDict [L] with rgb, depth, gps, compass, tilt, prev_action,
    objectgoal, action, traj_id) and write the cache to `out_dir` atomically."""
    pieces = []
    backbones.eval()
    for traj in tqdm(trajectories, total=total, desc="encode frames"):
        td = _trajectory_features(traj, backbones, with_bev)
        td["traj_id"] = torch.full((td.shape[0],), int(np.asarray(traj["traj_id"]).reshape(-1)[0]), dtype=torch.long)
        pieces.append(td)
    return write_feature_cache(pieces, out_dir, backbone=backbone_id(backbones), with_bev=with_bev, source=source)


def write_feature_cache(pieces: Sequence[TensorDict], out_dir: Path, *, backbone: str, with_bev: bool,
                        source: dict | None = None) -> Path:
    """Write already encoded trajectories (each with the cache keys of the module docstring, `traj_id` and
    `category` among them) as a cache folder, atomically: what `build_feature_cache` does after encoding,
    and how on-policy (DAgger) states, whose features the rollout computed, become training data."""
    out_dir = Path(out_dir)
    tmp = out_dir.with_name(f".{out_dir.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    if not pieces:
        raise FeatureCacheError("no trajectories to encode")
    index, start = [], 0
    for td in pieces:
        index.append({"start": start, "length": td.shape[0], "traj_id": int(td["traj_id"][0]),
                      "category": int(td["category"][0])})
        start += td.shape[0]
    frames = torch.cat(list(pieces), dim=0)
    tmp.mkdir(parents=True)
    frames.memmap_(tmp / "frames")
    meta = {"format": CACHE_FORMAT, "backbone": backbone, "with_bev": with_bev,
            "frames": start, "trajectories": index, "source": source or {}}
    (tmp / "index.json").write_text(json.dumps(meta))
    if _same_cache(out_dir, meta):  # another process built the same cache meanwhile and may be reading it
        shutil.rmtree(tmp)
        return out_dir
    if out_dir.exists():
        shutil.rmtree(out_dir)
    os.replace(tmp, out_dir)
    return out_dir


def _same_cache(out_dir: Path, meta: dict) -> bool:
    try:
        return json.loads((out_dir / "index.json").read_text()) == meta
    except (OSError, ValueError):
        return False


class FeatureCache:
    """A built cache: `frames` (memmapped TensorDict [N]) and per-trajectory slices."""

    def __init__(self, directory: Path):
        self.directory = Path(directory)
        index = self.directory / "index.json"
        if not index.is_file():
            raise FeatureCacheError(f"no feature cache at {self.directory}")
        try:
            self.meta = json.loads(index.read_text())
        except json.JSONDecodeError:
            raise FeatureCacheError(f"feature cache index {index} is corrupt; delete {self.directory}") from None
        if self.meta.get("format") != CACHE_FORMAT:
            raise FeatureCacheError(f"feature cache {self.directory} has format {self.meta.get('format')!r}, "
                                    f"expected {CACHE_FORMAT!r}")
        try:
            self.frames = TensorDict.load_memmap(self.directory / "frames")
        except Exception as e:  # noqa: BLE001 - a truncated or missing memmap
            raise FeatureCacheError(f"feature cache {self.directory} is unreadable ({type(e).__name__}); "
                                    "delete it to rebuild") from None
        if self.frames.shape[0] != self.meta["frames"]:
            raise FeatureCacheError(f"feature cache {self.directory} holds {self.frames.shape[0]} frames, "
                                    f"its index says {self.meta['frames']}; delete it to rebuild")

    @property
    def trajectories(self) -> list[dict]:
        return self.meta["trajectories"]

    def __len__(self) -> int:
        return len(self.trajectories)

    def trajectory(self, i: int) -> TensorDict:
        t = self.trajectories[i]
        return self.frames[t["start"]:t["start"] + t["length"]]

    def nbytes(self) -> int:
        return sum(int(v.numel() * v.element_size()) for v in self.frames.values(include_nested=True,
                                                                                  leaves_only=True))

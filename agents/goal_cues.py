"""Goal cues: a frozen detector's answer to "is *my* goal in view, how far, and on which side?".

Why: agents on CLIP features get goal relevance almost for free (image features against the goal's text
embedding). The small backbones were pretrained to predict, per category, visibility, distance and image
band through linear heads (`BackbonePretrainObjective`) that are not shipped with them, so a policy on
their features must learn a goal-conditioned detector again from behaviour cloning alone, where a
demonstration has one `stop` label. The goal detector is those heads refitted on the *frozen* features of
the pretraining frames (pretraining houses only, never demonstration or evaluation houses) and frozen like
the backbones; the encoder reads the goal category's row of its output (`cue_vector`) and projects it like
any other input. Off by default (`PolicyConfig.goal_cues`): the paper's encoder has no such part.

Files, beside the backbones they were fitted to: `goal_detector.pt` (heads) and `goal_detector.json`
(format, sha256 of the heads, sha256 of the backbone weights, data seeds, fit summary); loading checks both
hashes, so a detector never meets features of other backbones.

Examples:
    >>> import torch
    >>> detector = GoalDetector(rgb_dim=8, depth_dim=4)
    >>> detector.cue_vector(torch.zeros(2, 8), torch.zeros(2, 4), torch.tensor([0, 3])).shape
    torch.Size([2, 6])
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from cnav_sapien.constants import NUM_CATEGORIES
from cnav_sapien.fileio import atomic_write_bytes, file_sha256

from .backbones import (
    BackboneError,
    BackbonePretrainObjective,
    FrozenBackbones,
    check_weights_file,
    manifest_identity,
    read_json_manifest,
    read_manifest,
)
from .files import atomic_torch_save

DETECTOR_FORMAT = "cnav-goal-detector/1"
DETECTOR_WEIGHTS = "goal_detector.pt"
DETECTOR_MANIFEST = "goal_detector.json"
CUE_COLUMNS = 4
"""image bands (left to right) of the detector's band head: those of the pretraining frames' labels"""
CUE_DIM = 2 + CUE_COLUMNS
"""p(visible), distance, p(band) per band"""
DISTANCE_SCALE = 5.0
"""metres: the predicted distance is divided by this and clipped to [0, 2], so the cue stays O(1)"""


class GoalDetector(nn.Module):
    """Frozen linear heads on [relu(rgb_feat), relu(depth_feat)] (the pretraining objective's layout).

    The weights are buffers, not parameters: no optimiser, LoRA or merge ever changes them, and they travel in
    the policy's state dict (a checkpoint needs no detector file). `fitted` stays False until `load_heads`; a
    forward pass before that raises instead of feeding zeros to the policy.
    """

    def __init__(self, rgb_dim: int, depth_dim: int, *, num_categories: int = NUM_CATEGORIES,
                 columns: int = CUE_COLUMNS):
        super().__init__()
        joint = rgb_dim + depth_dim
        self.num_categories, self.columns = num_categories, columns
        self.register_buffer("visible_weight", torch.zeros(num_categories, joint))
        self.register_buffer("visible_bias", torch.zeros(num_categories))
        self.register_buffer("distance_weight", torch.zeros(num_categories, joint))
        self.register_buffer("distance_bias", torch.zeros(num_categories))
        self.register_buffer("bands_weight", torch.zeros(num_categories * columns, joint))
        self.register_buffer("bands_bias", torch.zeros(num_categories * columns))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    def load_heads(self, heads: Mapping[str, torch.Tensor]) -> GoalDetector:
        """Copy the heads of a fitted detector (`load_goal_detector`) in; shapes must match."""
        for name, value in heads.items():
            if name == "fitted":
                continue
            own = getattr(self, name)
            if own.shape != value.shape:
                raise BackboneError(f"goal detector head {name} has shape {tuple(value.shape)}, the policy's "
                                    f"features need {tuple(own.shape)} (fitted to other backbones?)")
            own.copy_(value)
        self.fitted.fill_(True)
        return self

    @classmethod
    def from_heads(cls, heads: Mapping[str, torch.Tensor]) -> GoalDetector:
        """A fitted detector of the heads' own shapes (`load_goal_detector`'s output), for users of the detector
        outside a policy (the frontier agent): only the joint [rgb, depth] width matters to the heads, so the
        whole width is taken as rgb."""
        categories, joint = (int(n) for n in heads["visible_weight"].shape)
        columns = int(heads["bands_weight"].shape[0]) // categories
        return cls(rgb_dim=joint, depth_dim=0, num_categories=categories, columns=columns).load_heads(heads)

    @classmethod
    def from_objective(cls, objective: BackbonePretrainObjective, rgb_dim: int, depth_dim: int) -> GoalDetector:
        detector = cls(rgb_dim, depth_dim, num_categories=objective.num_categories, columns=objective.columns)
        heads = {"visible_weight": objective.visible.weight, "visible_bias": objective.visible.bias,
                 "distance_weight": objective.distance.weight, "distance_bias": objective.distance.bias,
                 "bands_weight": objective.bands.weight, "bands_bias": objective.bands.bias}
        return detector.load_heads({k: v.detach().cpu() for k, v in heads.items()})

    def logits(self, rgb_feat: torch.Tensor, depth_feat: torch.Tensor) -> dict[str, torch.Tensor]:
        """All categories: visible logits [.., C], distance [.., C] (metres), band logits [.., C, columns]."""
        if not bool(self.fitted):
            raise BackboneError("goal detector not loaded: fit it with scripts/fit_goal_detector.py and load it "
                                "with load_goal_detector (or load a checkpoint that has it)")
        joint = torch.cat([F.relu(rgb_feat.float()), F.relu(depth_feat.float())], dim=-1)
        bands = F.linear(joint, self.bands_weight, self.bands_bias)
        return {"visible": F.linear(joint, self.visible_weight, self.visible_bias),
                "distance": F.linear(joint, self.distance_weight, self.distance_bias),
                "bands": bands.reshape(*bands.shape[:-1], self.num_categories, self.columns)}

    def cue_vector(self, rgb_feat: torch.Tensor, depth_feat: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """[.., CUE_DIM] for the goal category of each frame: p(visible), distance / DISTANCE_SCALE clipped to
        [0, 2], p(band) per band. `goal` has the features' leading shape (category indices)."""
        out = self.logits(rgb_feat, depth_feat)
        goal = goal.long().unsqueeze(-1)
        visible = torch.sigmoid(out["visible"].gather(-1, goal))
        distance = (out["distance"].gather(-1, goal) / DISTANCE_SCALE).clamp(0.0, 2.0)
        index = goal.unsqueeze(-1).expand(*goal.shape[:-1], 1, self.columns)
        bands = torch.sigmoid(out["bands"].gather(-2, index).squeeze(-2))
        return torch.cat([visible, distance, bands], dim=-1)


def _heads_state(detector: GoalDetector) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu() for k, v in detector.state_dict().items() if k != "fitted"}


def detector_metrics(detector: GoalDetector, rgb_feat: torch.Tensor, depth_feat: torch.Tensor,
                     frames: Mapping[str, torch.Tensor]) -> dict[str, float]:
    """How well the detector answers on labelled frames: visible BCE, precision and recall at p = 0.5 over
    (frame, category) pairs, mean absolute distance error where visible, band BCE."""
    with torch.no_grad():
        out = detector.logits(rgb_feat, depth_feat)
        visible = frames["visible"].bool()
        pred = out["visible"] > 0
        true_pos = float((pred & visible).sum())
        distance = frames["distance"].float()
        valid = torch.isfinite(distance)
        return {
            "visible_bce": round(float(F.binary_cross_entropy_with_logits(out["visible"], visible.float())), 4),
            "visible_precision": round(true_pos / max(1.0, float(pred.sum())), 4),
            "visible_recall": round(true_pos / max(1.0, float(visible.sum())), 4),
            "distance_mae_m": round(float((out["distance"][valid] - distance[valid]).abs().mean()), 4)
            if valid.any() else float("nan"),
            "bands_bce": round(float(F.binary_cross_entropy_with_logits(out["bands"], frames["columns"].float())), 4),
            "frames": int(len(visible)),
        }


def fit_goal_detector(backbones: FrozenBackbones, frames: Mapping[str, torch.Tensor], *, epochs: int = 40,
                      batch_size: int = 256, lr: float = 3e-3, weight_decay: float = 1e-4, seed: int = 0,
                      val_frames: Mapping[str, torch.Tensor] | None = None, progress: bool = True
                      ) -> tuple[GoalDetector, dict]:
    """Fit the detector's heads on the frozen features of labelled frames (`render_pretrain_frames` output);
    the backbones do not change. Same losses as the backbones' pretraining, without its contrastive term.
    Returns the detector and a summary (training metrics, and held-out ones with `val_frames`)."""
    torch.manual_seed(seed)
    rgb_feat, depth_feat = backbones.encode_frames(frames["rgb"], frames["depth"].float())
    columns = int(frames["columns"].shape[-1])
    objective = BackbonePretrainObjective(backbones.rgb_dim, backbones.depth_dim, columns=columns,
                                          contrastive_weight=0.0)
    heads = [*objective.visible.parameters(), *objective.distance.parameters(), *objective.bands.parameters()]
    optim = torch.optim.AdamW(heads, lr=lr, weight_decay=weight_decay)
    generator = torch.Generator().manual_seed(seed)
    n = len(rgb_feat)
    per_epoch = max(1, n // batch_size)  # full batches only (one batch of all frames when there are fewer)
    steps = epochs * per_epoch
    sched = torch.optim.lr_scheduler.LambdaLR(optim, lambda s: max(0.0, 1.0 - s / steps))
    visible, distance, bands = frames["visible"].float(), frames["distance"].float(), frames["columns"].float()
    bar = tqdm(total=steps, desc="fit goal detector", disable=not progress)
    for _ in range(epochs):
        order = torch.randperm(n, generator=generator)
        for idx in order.split(batch_size)[:per_epoch]:
            loss, logs = objective(rgb_feat[idx], depth_feat[idx], visible[idx], distance[idx], bands[idx])
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
            sched.step()
            bar.update(1)
            bar.set_postfix(loss=f"{logs['loss']:.3f}")
    bar.close()
    detector = GoalDetector.from_objective(objective, backbones.rgb_dim, backbones.depth_dim)
    summary = {"epochs": epochs, "batch_size": batch_size, "lr": lr, "seed": seed, "steps": steps,
               "train": detector_metrics(detector, rgb_feat, depth_feat, frames)}
    if val_frames is not None and len(val_frames["rgb"]):
        val_rgb, val_depth = backbones.encode_frames(val_frames["rgb"], val_frames["depth"].float())
        summary["validation"] = detector_metrics(detector, val_rgb, val_depth, val_frames)
    return detector, summary


def save_goal_detector(backbones_dir: str | Path, detector: GoalDetector, *, data_seeds: Sequence[int] = (),
                       fit: dict | None = None) -> Path:
    """Write the heads and their manifest beside the backbones of `backbones_dir` (whose hash it records)."""
    backbones_dir = Path(backbones_dir)
    backbone_manifest = read_manifest(backbones_dir)
    weights = backbones_dir / DETECTOR_WEIGHTS
    atomic_torch_save(_heads_state(detector), weights)
    manifest = {"format": DETECTOR_FORMAT, "weights": DETECTOR_WEIGHTS, "sha256": file_sha256(weights),
                "backbones_sha256": manifest_identity(backbone_manifest), "columns": detector.columns,
                "data_seeds": [int(s) for s in data_seeds], "fit": fit or {}}
    atomic_write_bytes(backbones_dir / DETECTOR_MANIFEST, (json.dumps(manifest, indent=2) + "\n").encode())
    return backbones_dir


def load_goal_detector(backbones_dir: str | Path) -> dict[str, torch.Tensor]:
    """The fitted heads beside the backbones of `backbones_dir`, after checking their own sha256 and that they
    were fitted to exactly these backbone weights; one-line `BackboneError` otherwise."""
    backbones_dir = Path(backbones_dir)
    path = backbones_dir / DETECTOR_MANIFEST
    if not path.is_file():
        raise BackboneError(f"no goal detector in {backbones_dir} (fit one: python scripts/fit_goal_detector.py "
                            f"--backbones {backbones_dir})")
    manifest = read_json_manifest(path, DETECTOR_FORMAT, "goal detector")
    backbones_sha = manifest_identity(read_manifest(backbones_dir))
    if manifest.get("backbones_sha256") != backbones_sha:
        raise BackboneError(f"goal detector in {backbones_dir} was fitted to other backbone weights or layout "
                            f"({str(manifest.get('backbones_sha256'))[:12]}..., these are {backbones_sha[:12]}...); "
                            "refit it with scripts/fit_goal_detector.py")
    weights = backbones_dir / manifest["weights"]
    check_weights_file(weights, manifest["sha256"], "goal detector")
    return torch.load(weights, map_location="cpu", weights_only=True)

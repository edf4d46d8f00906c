"""The multimodal encoder f: trainable projections of cached backbone features, pose, previous action, goal.

Why only projections: the backbones are frozen (paper Sec. 5.1), so `f` is the part that trains, that the
continual strategies distill (L_KD on f's output) and whose output h_t = f(o_t) the feature buffer stores.
Everything the decoder needs must therefore be inside h_t: for the bev arch the top-down map is encoded here
(a small CNN) and concatenated; for the LLM arch the goal is in the prompt instead of h_t.

Dims (paper appendix A): rgb 256, depth 128, pose 64, previous action 32, goal 32 (= 512, + bev_dim);
LLM: rgb 400, depth 400, pose 64, previous action 32 (= 896). Pose is (gps x, gps y, sin, cos compass).

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from agents.encoder import MultimodalEncoder
    >>> enc = MultimodalEncoder(rgb_dim=512, depth_dim=128, goal="learned")
    >>> obs = TensorDict({"rgb_feat": torch.zeros(2, 3, 512), "depth_feat": torch.zeros(2, 3, 128),
    ...                   "gps": torch.zeros(2, 3, 2), "compass": torch.zeros(2, 3, 1),
    ...                   "prev_action": torch.zeros(2, 3, dtype=torch.long),
    ...                   "objectgoal": torch.zeros(2, 3, dtype=torch.long)}, batch_size=[2, 3])
    >>> enc(obs).shape
    torch.Size([2, 3, 512])
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import nn

from cnav_sapien.constants import NO_PREV_ACTION, NUM_CATEGORIES

from .bev_map import BEV_CHANNELS
from .goal_cues import CUE_DIM, GoalDetector
from .hyperparams import PAPER

GOAL_KINDS = ("text", "learned")


class BevMapEncoder(nn.Module):
    """Egocentric map [N, C, S, S] -> [N, out_dim]: three stride-2 convolutions and a linear layer.

    The maps go through the convolutions in `channels_last` layout: with two input channels oneDNN's
    backward pass is 2.4x faster so (0.31 vs 0.74 s for 3,072 maps on one thread, timed by hand:
    docs/experiments/measured-numbers.md), with the same result to float rounding; in plain layout these
    0.5 M multiply-adds per frame took 29 % of a bev training step."""

    def __init__(self, *, channels: int = len(BEV_CHANNELS), size: int = 32, out_dim: int = 128):
        super().__init__()
        self.convs = nn.Sequential(
            nn.Conv2d(channels, 16, 3, stride=2, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(inplace=True),
            nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.ReLU(inplace=True),
            nn.Flatten(),
        )
        reduced = -(-size // 8)
        self.fc = nn.Linear(32 * reduced * reduced, out_dim)
        self.out_dim = out_dim

    def forward(self, bev_map: torch.Tensor) -> torch.Tensor:
        return self.fc(self.convs(bev_map.float().contiguous(memory_format=torch.channels_last)))


class MultimodalEncoder(nn.Module):
    """f(o_t): concatenated projections; works on any leading shape ([B, T] sequences or [B] steps).

    Args:
        rgb_dim / depth_dim: sizes of the cached backbone features.
        proj_dims: (rgb, depth, pose, prev action[, goal]); 5 entries with a goal, 4 without (LLM).
        goal: "text" (the cached 384-d name embedding through a linear layer; needs `goal_table`),
            "learned" (an embedding table per category) or None (no goal part: the LLM's prompt has it).
        goal_table: [NUM_CATEGORIES, 384] name embeddings (`agents.goal_text.load_goal_embeddings()`).
        bev_dim: size of the map encoding (0: no map part); bev_channels / bev_size: the map's shape.
        feature_dropout: dropout on the cached backbone features before their projections, in training only.
            Why: a few hundred demonstrations let the decoder memorise house-specific feature patterns; dropping
            feature entries pushes it toward the redundant, semantic ones that carry over to unseen houses.
        goal_detector / cue_dim: a frozen `GoalDetector` whose goal-category answer (`cue_vector`, from the
            raw cached features) is projected to `cue_dim` and concatenated as the part "goal_cues" (None: no
            such part, the paper's encoder). It needs the goal, so it works with `goal=None` (LLM) as well.
    """

    def __init__(self, *, rgb_dim: int, depth_dim: int, proj_dims: Sequence[int] = PAPER.proj_dims,
                 goal: str | None = "text", goal_table: torch.Tensor | None = None, bev_dim: int = 0,
                 bev_channels: int = len(BEV_CHANNELS), bev_size: int = 32, feature_dropout: float = 0.0,
                 goal_detector: GoalDetector | None = None, cue_dim: int = 32):
        super().__init__()
        self.feature_dropout = nn.Dropout(feature_dropout)
        if goal is not None and goal not in GOAL_KINDS:
            raise ValueError(f"unknown goal embedding {goal!r} (expected one of: {', '.join(GOAL_KINDS)})")
        expected = 4 if goal is None else 5
        if len(proj_dims) != expected:
            raise ValueError(f"proj_dims {tuple(proj_dims)} needs {expected} entries with goal={goal!r}")
        self.rgb = nn.Linear(rgb_dim, proj_dims[0])
        self.depth = nn.Linear(depth_dim, proj_dims[1])
        self.pose = nn.Linear(4, proj_dims[2])
        self.prev_action = nn.Embedding(NO_PREV_ACTION + 1, proj_dims[3])
        self.goal_kind = goal
        if goal == "text":
            if goal_table is None or goal_table.shape[0] != NUM_CATEGORIES:
                raise ValueError(f"goal='text' needs a goal_table of {NUM_CATEGORIES} rows")
            self.register_buffer("goal_table", goal_table.float().clone())
            self.goal = nn.Linear(goal_table.shape[1], proj_dims[4])
        elif goal == "learned":
            self.goal = nn.Embedding(NUM_CATEGORIES, proj_dims[4])
        self.bev = BevMapEncoder(channels=bev_channels, size=bev_size, out_dim=bev_dim) if bev_dim else None
        self.goal_detector = goal_detector
        self.goal_cues = nn.Linear(CUE_DIM, cue_dim) if goal_detector is not None else None
        self.parts = {"rgb": proj_dims[0], "depth": proj_dims[1], "pose": proj_dims[2],
                      "prev_action": proj_dims[3]}
        if goal is not None:
            self.parts["goal"] = proj_dims[4]
        if bev_dim:
            self.parts["bev"] = bev_dim
        if goal_detector is not None:
            self.parts["goal_cues"] = cue_dim
        self.out_dim = sum(self.parts.values())

    def forward(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        rgb = obs["rgb_feat"]
        lead = rgb.shape[:-1]
        compass = obs["compass"].reshape(*lead, -1)[..., :1].float()
        pose = torch.cat([obs["gps"].float(), torch.sin(compass), torch.cos(compass)], dim=-1)
        parts = [self.rgb(self.feature_dropout(rgb.float())),
                 self.depth(self.feature_dropout(obs["depth_feat"].float())), self.pose(pose),
                 self.prev_action(obs["prev_action"].reshape(lead).long())]
        if self.goal_kind == "text":
            parts.append(self.goal(self.goal_table[obs["objectgoal"].reshape(lead).long()]))
        elif self.goal_kind == "learned":
            parts.append(self.goal(obs["objectgoal"].reshape(lead).long()))
        if self.bev is not None:
            bev = obs["bev_map"]
            parts.append(self.bev(bev.reshape(-1, *bev.shape[-3:])).reshape(*lead, -1))
        if self.goal_detector is not None:
            cues = self.goal_detector.cue_vector(rgb, obs["depth_feat"], obs["objectgoal"].reshape(lead))
            parts.append(self.goal_cues(cues))
        return torch.cat(parts, dim=-1)

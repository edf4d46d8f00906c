"""Model sizes the rollout tests share: small enough that a closed-loop episode costs only the rendering."""

from __future__ import annotations

import torch

from agents.backbones import SmallBackboneConfig
from agents.goal_cues import GoalDetector
from agents.policy import PolicyConfig


def tiny_backbone_config(image_size: int) -> SmallBackboneConfig:
    """8-channel CNNs giving 16-d RGB and 8-d depth features (what `TINY_POLICY` expects)."""
    return SmallBackboneConfig(image_size=image_size, rgb_channels=(8, 8, 8), rgb_dim=16,
                               depth_channels=(8, 8, 8), depth_dim=8)


TINY_POLICY = PolicyConfig(rgb_dim=16, depth_dim=8, d_model=32, num_heads=4, ff_dim=64, transformer_layers=1,
                           rnn_hidden=32, bev_dim=16)


def random_heads(rgb_dim: int, depth_dim: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random goal-detector heads for features of these sizes (what `GoalDetector.load_heads` takes)."""
    g = torch.Generator().manual_seed(seed)
    shapes = GoalDetector(rgb_dim, depth_dim).state_dict()
    return {k: torch.randn(v.shape, generator=g) for k, v in shapes.items() if k != "fitted"}

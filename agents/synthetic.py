"""Synthetic batches in the training-data contract, for tests and benchmarks of anything that consumes
policies (strategies, buffers, runners) without rendering a frame.

`random_batch` fills every key with noise of the right shape and dtype; `toy_batch` is a learnable task
(the expert action is a function of the goal and of one rgb feature), used to check that each arch learns.

Examples:
    >>> from agents.policy import PolicyConfig
    >>> from agents.synthetic import random_batch
    >>> batch = random_batch("bev", PolicyConfig(), batch_size=2, steps=5)
    >>> batch["bev_map"].shape
    torch.Size([2, 5, 2, 32, 32])
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from cnav_sapien.constants import NO_PREV_ACTION, NUM_ACTIONS, NUM_CATEGORIES

from .policy import PolicyConfig


def random_batch(arch: str, config: PolicyConfig, *, batch_size: int, steps: int, seed: int = 0,
                 lengths: torch.Tensor | None = None) -> TensorDict:
    """A [batch_size, steps] batch of random inputs; `lengths` [B] makes the rows right-padded."""
    g = torch.Generator().manual_seed(seed)
    b, t = batch_size, steps
    action = torch.randint(0, NUM_ACTIONS, (b, t), generator=g)
    prev = torch.cat([torch.full((b, 1), NO_PREV_ACTION), action[:, :-1]], dim=1)
    goal = torch.randint(0, NUM_CATEGORIES, (b, 1), generator=g).expand(b, t).clone()
    lengths = lengths if lengths is not None else torch.full((b,), t)
    data = {
        "rgb_feat": torch.randn(b, t, config.rgb_dim, generator=g),
        "depth_feat": torch.randn(b, t, config.depth_dim, generator=g),
        "gps": torch.randn(b, t, 2, generator=g),
        "compass": torch.rand(b, t, 1, generator=g) * 6.28 - 3.14,
        "prev_action": prev,
        "objectgoal": goal,
        "action": action,
        "mask": torch.arange(t).unsqueeze(0) < lengths.unsqueeze(1),
    }
    if arch == "bev":
        data["bev_map"] = (torch.rand(b, t, config.bev_channels, config.bev_size, config.bev_size, generator=g)
                           > 0.7).float()
    return TensorDict(data, batch_size=[b, t])


def toy_batch(arch: str, config: PolicyConfig, *, batch_size: int, steps: int, seed: int = 0,
              goals: tuple[int, ...] = (0, 1, 2)) -> TensorDict:
    """A learnable batch: action_t = (2 * goal_index + [rgb_feat_t[0] > 0]) mod NUM_ACTIONS.

    The goal is drawn from `goals` (indices into CATEGORIES), so the task needs the goal input (features for
    rnn / transformer / bev, the prompt for llm) and the current observation; previous actions follow the
    expert, as in demonstrations.
    """
    batch = random_batch(arch, config, batch_size=batch_size, steps=steps, seed=seed)
    g = torch.Generator().manual_seed(seed + 1)
    pick = torch.randint(0, len(goals), (batch_size, 1), generator=g)
    goal = torch.tensor(goals)[pick].expand(batch_size, steps).clone()
    action = (2 * pick + (batch["rgb_feat"][..., 0] > 0).long()) % NUM_ACTIONS
    batch["objectgoal"] = goal
    batch["action"] = action
    batch["prev_action"] = torch.cat([torch.full((batch_size, 1), NO_PREV_ACTION), action[:, :-1]], dim=1)
    return batch

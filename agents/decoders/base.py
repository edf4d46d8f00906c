"""What every action decoder pi implements: sequence decoding for training, step decoding for rollout."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn


class DecoderError(ValueError):
    """A decoder asked for something it cannot do (too long an episode, a missing input)."""


class ActionDecoder(nn.Module):
    """pi(a_t | h_1..t): maps feature sequences to action logits, causally.

    `forward(features [B, T, D], batch) -> logits [B, T, NUM_ACTIONS]`, where logits at t depend on
    features[:, :t+1] only. `step(feature [B, D], step_obs, state) -> (logits [B, NUM_ACTIONS], state)` is
    the same computation one step at a time; `initial_state(batch_size)` starts an episode. `batch` and
    `step_obs` carry the non-feature inputs (`mask`; `objectgoal` for the LLM prompt). Valid steps form a
    prefix of each row (padding at the end), so causality makes padding harmless.
    """

    feature_dim: int

    def forward(self, features: torch.Tensor, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        raise NotImplementedError

    def initial_state(self, batch_size: int) -> object:
        raise NotImplementedError

    def step(self, feature: torch.Tensor, step_obs: Mapping[str, torch.Tensor], state: object
             ) -> tuple[torch.Tensor, object]:
        raise NotImplementedError

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

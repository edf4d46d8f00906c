"""RNN decoder: a 2-layer LSTM over h_1..t (paper Sec. 5.1), as in Habitat-Web / PIRLNav."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn

from cnav_sapien.constants import NUM_ACTIONS

from ..hyperparams import PAPER
from .base import ActionDecoder


class RNNDecoder(ActionDecoder):
    """LSTM(feature_dim -> hidden, `layers`) and a linear action head; the state is the LSTM's (h, c).

    Examples:
        >>> import torch
        >>> dec = RNNDecoder(512, hidden=64)
        >>> dec(torch.zeros(2, 5, 512), {}).shape
        torch.Size([2, 5, 6])
    """

    def __init__(self, feature_dim: int, *, hidden: int = 512, layers: int = PAPER.lstm_layers):
        super().__init__()
        self.feature_dim = feature_dim
        self.lstm = nn.LSTM(feature_dim, hidden, num_layers=layers, batch_first=True)
        self.head = nn.Linear(hidden, NUM_ACTIONS)

    def forward(self, features: torch.Tensor, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        out, _ = self.lstm(features)
        return self.head(out)

    def initial_state(self, batch_size: int) -> tuple[torch.Tensor, torch.Tensor]:
        shape = (self.lstm.num_layers, batch_size, self.lstm.hidden_size)
        return torch.zeros(shape, device=self.device), torch.zeros(shape, device=self.device)

    def step(self, feature: torch.Tensor, step_obs: Mapping[str, torch.Tensor],
             state: tuple[torch.Tensor, torch.Tensor]) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        out, state = self.lstm(feature.unsqueeze(1), state)
        return self.head(out[:, 0]), state

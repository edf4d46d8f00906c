"""Transformer decoder: a 4-layer causal (GPT-style, pre-norm) transformer over h_1..t (paper Sec. 5.1).

Why written out instead of `nn.TransformerEncoder`: step-by-step rollout needs a key/value cache, and LoRA
(peft) adapts `nn.Linear` layers, which `nn.MultiheadAttention` hides behind a fused in-projection
parameter. Here every projection is an `nn.Linear` (`qkv`, `out`, `fc1`, `fc2`, `input`, `head`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from cnav_sapien.constants import NUM_ACTIONS

from ..hyperparams import PAPER
from ..padding import pack, packable_mask, unpack
from .base import ActionDecoder, DecoderError

POSITION_KINDS = ("learned", "sinusoidal")


def sinusoidal_positions(max_len: int, dim: int) -> torch.Tensor:
    pos = torch.arange(max_len, dtype=torch.float32).unsqueeze(1)
    freq = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    table = torch.zeros(max_len, dim)
    table[:, 0::2] = torch.sin(pos * freq)
    table[:, 1::2] = torch.cos(pos * freq)[:, : dim // 2]
    return table


class CausalSelfAttention(nn.Module):
    def __init__(self, dim: int, heads: int, dropout: float):
        super().__init__()
        if dim % heads:
            raise ValueError(f"d_model {dim} is not divisible by num_heads {heads}")
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        self.dropout = dropout

    def forward(self, x: torch.Tensor, cache: tuple[torch.Tensor, torch.Tensor] | None = None,
                valid: torch.Tensor | None = None) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """x [B, T, D]; with `cache` (keys, values of earlier steps) x holds the new steps only; with `valid`
        (a prefix mask [B, T], `agents.padding`) x holds the valid steps only, [N, D], and so does the output."""
        qkv = self.qkv(x)
        if valid is not None:
            qkv = unpack(qkv, valid)
        b, t, d = qkv.shape[0], qkv.shape[1], x.shape[-1]
        q, k, v = qkv.view(b, t, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        if cache is not None:
            if t > 1:
                raise DecoderError("the cached attention takes one new step at a time")
            k, v = torch.cat([cache[0], k], dim=2), torch.cat([cache[1], v], dim=2)
        y = F.scaled_dot_product_attention(q, k, v, is_causal=cache is None and t > 1,
                                           dropout_p=self.dropout if self.training else 0.0)
        y = y.transpose(1, 2).reshape(b, t, d)
        return self.out(y if valid is None else pack(y, valid)), (k, v)


class Block(nn.Module):
    def __init__(self, dim: int, heads: int, ff_dim: int, dropout: float, attention_dropout: float | None = None):
        super().__init__()
        self.ln1 = nn.LayerNorm(dim)
        self.attn = CausalSelfAttention(dim, heads, dropout if attention_dropout is None else attention_dropout)
        self.ln2 = nn.LayerNorm(dim)
        self.fc1 = nn.Linear(dim, ff_dim)
        self.fc2 = nn.Linear(ff_dim, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, cache: tuple[torch.Tensor, torch.Tensor] | None = None,
                valid: torch.Tensor | None = None) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """x [B, T, D], or its valid steps [N, D] with `valid` (see `CausalSelfAttention.forward`)."""
        a, cache = self.attn(self.ln1(x), cache, valid)
        x = x + self.drop(a)
        x = x + self.drop(self.fc2(F.gelu(self.fc1(self.ln2(x)))))
        return x, cache


@dataclass
class TransformerState:
    """Rollout state: the number of steps taken and each layer's cached keys and values."""

    t: int = 0
    kv: list[tuple[torch.Tensor, torch.Tensor] | None] = field(default_factory=list)


class TransformerDecoder(ActionDecoder):
    """Causal transformer over the feature sequence with learned or sinusoidal positions (`max_len` steps).

    Examples:
        >>> import torch
        >>> dec = TransformerDecoder(512, d_model=64, num_heads=4, ff_dim=128)
        >>> dec(torch.zeros(2, 5, 512), {}).shape
        torch.Size([2, 5, 6])
    """

    def __init__(self, feature_dim: int, *, d_model: int = 256, layers: int = PAPER.transformer_layers,
                 num_heads: int = 8, ff_dim: int = 1024, dropout: float = PAPER.transformer_dropout,
                 attention_dropout: float | None = None, positions: str = "learned", max_len: int = 512):
        """`dropout` on the inputs and the residual branches; `attention_dropout` on the attention probabilities
        (None: `dropout`). Why apart: attention dropout keeps `scaled_dot_product_attention` off its fused
        kernel, which materialises [B, heads, T, T] and made attention ~4.5x slower on a 2-core CPU at T ~ 330."""
        super().__init__()
        if positions not in POSITION_KINDS:
            raise ValueError(f"unknown positions {positions!r} (expected one of: {', '.join(POSITION_KINDS)})")
        self.feature_dim = feature_dim
        self.max_len = max_len
        self.input = nn.Linear(feature_dim, d_model)
        if positions == "learned":
            self.pos = nn.Parameter(torch.randn(max_len, d_model) * 0.02)
        else:
            self.register_buffer("pos", sinusoidal_positions(max_len, d_model), persistent=False)
        self.drop = nn.Dropout(dropout)
        self.blocks = nn.ModuleList(Block(d_model, num_heads, ff_dim, dropout, attention_dropout)
                                    for _ in range(layers))
        self.ln_f = nn.LayerNorm(d_model)
        self.head = nn.Linear(d_model, NUM_ACTIONS)

    def _check_len(self, t: int) -> None:
        if t > self.max_len:
            raise DecoderError(f"sequence of {t} steps exceeds the decoder's max_len {self.max_len}")

    def forward(self, features: torch.Tensor, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Logits [B, T, A]. With a padded prefix `mask` in `batch` every layer but attention runs on the valid
        steps only and the padded steps' logits are zeros (`agents.padding`: the same function where it is read,
        a fifth less work on the searching expert's batches)."""
        b, t = features.shape[:2]
        self._check_len(t)
        valid = packable_mask(batch.get("mask", None), (b, t))
        if valid is None:
            x = self.drop(self.input(features) + self.pos[:t])
        else:
            x = self.drop(self.input(pack(features, valid)) + pack(self.pos[:t].expand(b, t, -1), valid))
        for block in self.blocks:
            x, _ = block(x, valid=valid)
        logits = self.head(self.ln_f(x))
        return logits if valid is None else unpack(logits, valid)

    def initial_state(self, batch_size: int) -> TransformerState:
        return TransformerState(t=0, kv=[None] * len(self.blocks))

    def step(self, feature: torch.Tensor, step_obs: Mapping[str, torch.Tensor], state: TransformerState
             ) -> tuple[torch.Tensor, TransformerState]:
        self._check_len(state.t + 1)
        x = self.drop(self.input(feature.unsqueeze(1)) + self.pos[state.t])
        kv = []
        for block, cache in zip(self.blocks, state.kv, strict=True):
            x, cache = block(x, cache)
            kv.append(cache)
        return self.head(self.ln_f(x))[:, 0], TransformerState(t=state.t + 1, kv=kv)

"""Skipping the padded steps of a training batch in per-step layers.

Why: training batches are `[B, T]` trajectories padded to the longest of their length bucket, and in the
searching expert's demonstrations a fifth of a stage-2 batch's steps are padding (81 % valid; docs/agents.md).
Every per-step layer (the encoder's projections and map CNN, the decoder's input / qkv / out / feed-forward
projections, LayerNorms, dropout) spent that fifth on outputs that nothing reads: the losses are masked means,
and with valid steps a prefix of each row causal attention never lets a valid step look at a padded one. So
those layers run on the `N` valid steps only (`pack`), and only attention sees the `[B, T]` layout (`unpack`,
padding as zeros). The function is the same on the valid steps (to float rounding); padded outputs become zeros
instead of values nobody used. Dropout then draws masks for the valid steps only, so a training run's random
stream differs from one without packing (same distribution, not the same numbers bit for bit).

Examples:
    >>> import torch
    >>> mask = torch.tensor([[True, True, False], [True, False, False]])
    >>> valid = packable_mask(mask, (2, 3))
    >>> x = torch.arange(6.0).view(2, 3, 1)
    >>> pack(x, valid).flatten().tolist()
    [0.0, 1.0, 3.0]
    >>> unpack(pack(x, valid), valid).flatten().tolist()
    [0.0, 1.0, 0.0, 3.0, 0.0, 0.0]
    >>> packable_mask(torch.ones(2, 3, dtype=torch.bool), (2, 3)) is None  # nothing to skip
    True
"""

from __future__ import annotations

from collections.abc import Sequence

import torch


def packable_mask(mask: torch.Tensor | None, lead: Sequence[int]) -> torch.Tensor | None:
    """`mask` as bool `[B, T]` when it has the shape `lead`, its valid steps are a prefix of each row and some
    steps are padding; else None (run on the full layout: no mask, nothing padded, or a mask with holes, where
    a valid step may attend to an invalid one and skipping it would change the function)."""
    if mask is None or tuple(mask.shape) != tuple(lead) or mask.dim() != 2:
        return None
    valid = mask.bool()
    lengths = valid.sum(1, keepdim=True)
    if bool((lengths == valid.shape[1]).all()):
        return None
    prefix = torch.arange(valid.shape[1], device=valid.device).unsqueeze(0) < lengths
    return valid if bool(torch.equal(valid, prefix)) else None


def pack(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """The valid steps of `x [B, T, ...]` as `[N, ...]`, row by row."""
    return x[valid]


def unpack(packed: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """`packed [N, ...]` back into `[B, T, ...]` with zeros at the padded steps (differentiable)."""
    full = packed.new_zeros(*valid.shape, *packed.shape[1:])
    full[valid] = packed
    return full

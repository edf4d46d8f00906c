"""Weight averaging of policy checkpoints: a "model soup" of checkpoints fine-tuned from one parent.

Why: the stage-1 policies fail in unseen houses more than in train houses (the unseen furniture models).
Averaging the weights of checkpoints that were fine-tuned from the same parent on different data (DAgger
rounds in the train houses, in recoloured houses, in new houses) is the cheapest known remedy for a
distribution shift: it keeps one model (no extra inference cost, unlike an ensemble) and, where the
checkpoints share a loss basin, lands nearer its centre (Wortsman et al. 2022, "Model soups"; WiSE-FT).
Whether it helps here is measured on `val_unseen`, not assumed.

The same arithmetic is the continual Merge strategy's (`continual.strategies.merge.merge_state_dicts`, two
ingredients with the paper's weights), which calls `average_state_dicts`.

Examples:
    >>> import torch
    >>> average_state_dicts([{"w": torch.tensor([0.0])}, {"w": torch.tensor([2.0])}], [0.5, 0.5])["w"]
    tensor([1.])
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch

from .bc import BACKBONES_KEY, PolicyCheckpointError, load_policy, read_checkpoint
from .policy import NavPolicy


class WeightAverageError(ValueError):
    """Checkpoints or weights that cannot be averaged (other keys, arch, config or backbones)."""


def average_state_dicts(states: Sequence[dict[str, torch.Tensor]], weights: Sequence[float]
                        ) -> dict[str, torch.Tensor]:
    """`sum_i weights[i] * states[i]` for every floating-point entry (in float32 at least, cast back); integer
    and boolean entries (counters, flags) keep the first state's value. Weights must be non-negative and sum
    to 1, and every state must have the same keys."""
    if len(states) != len(weights) or not states:
        raise WeightAverageError(f"need one weight per state dict, got {len(states)} states and "
                                 f"{len(weights)} weights")
    if any(w < 0 for w in weights) or abs(sum(weights) - 1.0) > 1e-6:
        raise WeightAverageError(f"weights must be non-negative and sum to 1, got {list(weights)}")
    keys = set(states[0])
    for state in states[1:]:
        if set(state) != keys:
            diff = sorted(keys ^ set(state))
            raise WeightAverageError(f"cannot average state dicts with different keys (e.g. {diff[:3]})")
    averaged = {}
    for key, first in states[0].items():
        if not first.is_floating_point():
            averaged[key] = first
            continue
        dtype = torch.promote_types(first.dtype, torch.float32)
        total = sum(w * state[key].to(first.device, dtype) for w, state in zip(weights, states, strict=True))
        averaged[key] = total.to(first.dtype)
    return averaged


def average_checkpoints(paths: Sequence[str | Path], weights: Sequence[float] | None = None
                        ) -> tuple[NavPolicy, list[dict]]:
    """A policy whose weights average those of `paths` (uniform unless `weights`), and its ingredients
    (`{"checkpoint", "sha256", "weight"}` per input, what `scripts/average_policies.py` records). The
    checkpoints must share arch, config and backbones (a soup of different models is not one model); one-line
    `WeightAverageError` otherwise. The result keeps the first checkpoint's backbones id."""
    if len(paths) < 2:
        raise WeightAverageError(f"averaging needs at least two checkpoints, got {len(paths)}")
    weights = list(weights) if weights is not None else [1.0 / len(paths)] * len(paths)
    payloads = [read_checkpoint(p) for p in paths]
    first = payloads[0]
    for path, payload in zip(paths[1:], payloads[1:], strict=True):
        for what in ("arch", "config"):
            if payload[what] != first[what]:
                raise WeightAverageError(f"{path} has another {what} than {paths[0]}; only checkpoints of one "
                                         "model can be averaged")
        if payload["extra"].get(BACKBONES_KEY) != first["extra"].get(BACKBONES_KEY):
            raise WeightAverageError(f"{path} was trained on other backbones than {paths[0]} "
                                     f"({payload['extra'].get(BACKBONES_KEY)} vs {first['extra'].get(BACKBONES_KEY)})")
    policy = load_policy(paths[0])
    try:
        policy.load_state_dict(average_state_dicts([p["state_dict"] for p in payloads], weights))
    except RuntimeError as e:  # pragma: no cover - same config implies same shapes
        raise PolicyCheckpointError(f"averaged weights do not fit {paths[0]}: {str(e).splitlines()[0]}") from None
    ingredients = [{"checkpoint": str(path), "sha256": payload["sha256"], "weight": w}
                   for path, payload, w in zip(paths, payloads, weights, strict=True)]
    return policy, ingredients

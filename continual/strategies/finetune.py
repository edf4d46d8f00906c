"""Naive fine-tuning: each stage trains on its own data from the previous stage's weights, nothing else."""

from __future__ import annotations

from typing import ClassVar

from .base import Strategy


class FinetuneStrategy(Strategy):
    """Sequential fine-tuning (the lower bound): every hook is the base class's no-op.

    Examples:
        >>> from continual.strategies import make_strategy
        >>> make_strategy("finetune").memory_report()
        {'buffer_bytes': 0, 'raw_replay_bytes': 0, 'model_bytes': 0}
    """

    name: ClassVar[str] = "finetune"

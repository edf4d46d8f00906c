"""Learning without Forgetting: KL between the previous stage's and the current logits on current data."""

from __future__ import annotations

from collections.abc import Mapping
from typing import ClassVar

import torch
import torch.nn.functional as F

from agents.hyperparams import PAPER
from agents.policy import NavPolicy

from .base import StageData, Strategy, StrategyError, follow_device, frozen_copy, masked_mean, module_bytes


def lwf_kl(logits: torch.Tensor, teacher_logits: torch.Tensor, mask: torch.Tensor, temperature: float = 1.0
           ) -> torch.Tensor:
    """KL(p_teacher || p_current) of the action distributions at temperature T, times T^2, averaged over the
    valid steps of `mask` ([B, T] logits [B, T, A])."""
    log_p = F.log_softmax(logits.float() / temperature, dim=-1)
    log_q = F.log_softmax(teacher_logits.float() / temperature, dim=-1)
    kl = F.kl_div(log_p, log_q, reduction="none", log_target=True).sum(-1)
    return masked_mean(kl, mask) * temperature**2


class LwFStrategy(Strategy):
    """LwF (Li & Hoiem 2017) as in the paper's App. B: `coef * KL(old || new)` on the current stage's data.

    `before_stage` of stage k >= 1 keeps a frozen eval-mode copy of the incoming policy (the model after
    stage k-1); `extra_loss` runs it on the batch without gradients and adds the KL of its action logits
    to the current ones; `after_stage` drops it.

    Keyword Args:
        coef (float): weight of the KL term. Defaults to `PAPER.lwf_coef` (0.2).
        temperature (float): softmax temperature of both distributions. Defaults to 1.
        seed (int): unused (no randomness); kept for a uniform interface.
    """

    name: ClassVar[str] = "lwf"

    def __init__(self, *, coef: float = PAPER.lwf_coef, temperature: float = 1.0, seed: int = 0) -> None:
        super().__init__(seed=seed)
        if temperature <= 0:
            raise StrategyError(f"lwf temperature must be > 0, got {temperature}")
        self.coef = coef
        self.temperature = temperature
        self.teacher: NavPolicy | None = None

    def prepare_stage(self, stage_index: int, policy: NavPolicy, stage_data: StageData) -> None:
        self.teacher = frozen_copy(policy) if stage_index >= 1 else None
        if self.teacher is not None:
            self._model_bytes = module_bytes(self.teacher)

    def extra_loss(self, policy: NavPolicy, batch: Mapping[str, torch.Tensor], out: dict
                   ) -> tuple[torch.Tensor, dict[str, float]]:
        if self.teacher is None:
            return out["logits"].new_zeros(()), {}
        with torch.no_grad():
            teacher_logits = follow_device(self.teacher, out["logits"].device)(batch)["logits"]
        kl = lwf_kl(out["logits"], teacher_logits, batch["mask"], self.temperature)
        return self.coef * kl, {"lwf_kl": kl.item()}

    def finish_stage(self, stage_index: int, policy: NavPolicy, stage_data: StageData) -> None:
        self.teacher = None

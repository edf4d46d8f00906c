"""LoRA: low-rank adapters on the policy's linear layers during each stage, folded into the weights after it.

Choices (paper App. B gives r = 16, alpha = 2r, dropout 0.1 and nothing else):

* Stage 0 trains the whole model (the paper's stage-1 numbers are identical for every method); from
  stage 1 on only the adapters train, all other parameters (layer norms, embeddings, positions, the
  bev map CNN) are frozen for the stage.
* Adapters go on every `nn.Linear` of the policy, encoder projections and decoder alike (`scope="decoder"`
  restricts them to the decoder), except a linear layer whose weight is tied to another parameter (the
  LLM's `lm_head`, tied to the token embeddings and read directly for the action logits).
* `after_stage` folds W <- W + (alpha / r) B A (peft's `merge_and_unload`) and restores every parameter's
  `requires_grad`, so the stage checkpoint is a plain NavPolicy.
* The rnn arch is refused: the paper reports no LoRA for the LSTM decoder (its table has "-"), and an LSTM
  has no `nn.Linear` to adapt besides the action head.
"""

from __future__ import annotations

from typing import ClassVar

import torch
from torch import nn

from agents.hyperparams import PAPER
from agents.policy import NavPolicy

from .base import StageData, Strategy, StrategyError

LORA_ARCHS: tuple[str, ...] = ("transformer", "bev", "llm")
LORA_SCOPES: tuple[str, ...] = ("model", "decoder")


def check_lora_arch(arch: str) -> str:
    if arch not in LORA_ARCHS:
        raise StrategyError(f"method 'lora' does not support arch {arch!r} (the paper reports no LoRA for the "
                            f"LSTM decoder; expected one of: {', '.join(LORA_ARCHS)})")
    return arch


def lora_targets(policy: NavPolicy, scope: str = "model") -> list[str]:
    """Full names of the `nn.Linear` modules LoRA adapts: all of them (`scope="model"`) or the decoder's,
    without those whose weight is shared with another module (tied output heads)."""
    if scope not in LORA_SCOPES:
        raise StrategyError(f"unknown lora scope {scope!r} (expected one of: {', '.join(LORA_SCOPES)})")
    uses: dict[int, int] = {}
    for _, parameter in policy.named_parameters(remove_duplicate=False):
        uses[id(parameter)] = uses.get(id(parameter), 0) + 1
    prefix = "decoder." if scope == "decoder" else ""
    return [name for name, module in policy.named_modules()
            if isinstance(module, nn.Linear) and name.startswith(prefix) and uses[id(module.weight)] == 1]


class LoRAStrategy(Strategy):
    """Low-rank adaptation per stage (Hu et al. 2022), folded after each stage; see the module docstring.

    Keyword Args:
        rank (int): r. Defaults to `PAPER.lora_rank` (16).
        alpha (float): scaling numerator (adapter output times alpha / r). Defaults to `PAPER.lora_alpha` (32).
        dropout (float): dropout on the adapter input. Defaults to `PAPER.lora_dropout` (0.1).
        scope (str): "model" (encoder and decoder linear layers) or "decoder". Defaults to "model".
        first_stage_full (bool): train the whole model in stage 0. Defaults to True.
        seed (int): seeds the adapters' initialisation (stage k uses seed + k).
    """

    name: ClassVar[str] = "lora"

    def __init__(self, *, rank: int = PAPER.lora_rank, alpha: float = PAPER.lora_alpha,
                 dropout: float = PAPER.lora_dropout, scope: str = "model", first_stage_full: bool = True,
                 seed: int = 0) -> None:
        super().__init__(seed=seed)
        if rank < 1:
            raise StrategyError(f"lora rank must be >= 1, got {rank}")
        if scope not in LORA_SCOPES:
            raise StrategyError(f"unknown lora scope {scope!r} (expected one of: {', '.join(LORA_SCOPES)})")
        self.rank = rank
        self.alpha = alpha
        self.dropout = dropout
        self.scope = scope
        self.first_stage_full = first_stage_full
        self._tuner: nn.Module | None = None
        self._requires_grad: dict[str, bool] = {}

    @property
    def adapting(self) -> bool:
        """Whether adapters are injected (between `before_stage` and `after_stage` of a LoRA stage)."""
        return self._tuner is not None

    def first_stage_is_plain_bc(self) -> bool:
        """Stage 0 is plain BC only when it trains the whole model (`first_stage_full`), without adapters."""
        return self.first_stage_full

    def prepare_stage(self, stage_index: int, policy: NavPolicy, stage_data: StageData) -> None:
        check_lora_arch(policy.arch)
        if stage_index == 0 and self.first_stage_full:
            return
        from peft import LoraConfig, LoraModel

        targets = lora_targets(policy, self.scope)
        if not targets:
            raise StrategyError(f"lora found no nn.Linear to adapt in the {policy.arch} policy (scope {self.scope!r})")
        self._requires_grad = {name: p.requires_grad for name, p in policy.named_parameters()}
        config = LoraConfig(r=self.rank, lora_alpha=self.alpha, lora_dropout=self.dropout, target_modules=targets,
                            bias="none")
        training = policy.training
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.seed + stage_index)
            self._tuner = LoraModel(policy, config, "default")
        policy.train(training)

    def finish_stage(self, stage_index: int, policy: NavPolicy, stage_data: StageData) -> None:
        if self._tuner is None:
            return
        self._tuner.merge_and_unload()
        self._tuner = None
        for name, parameter in policy.named_parameters():
            parameter.requires_grad_(self._requires_grad.get(name, True))
        self._requires_grad = {}

"""LLM decoder: a Qwen2-architecture causal LM reading the paper's prompt and one observation slot per step.

Input sequence of an episode (paper appendix A):

    <prompt for the goal's name> <|observation|>_1 <|observation|>_2 ... <|observation|>_T

The embedding of each `<|observation|>` slot is replaced by the projected feature h_t; the action logits at
step t are the LM head's logits at slot t restricted to the six action tokens `<STOP>` ... `<LOOK_DOWN>`
(in ACTIONS order), i.e. the model predicts the action token that would follow the observation. Prompts of
a batch are left-padded (attention mask 0, positions counted from the first real token), so a sequence's
result does not depend on the batch it is in; rollout prefills the prompt with the first observation and
then feeds one slot per step through the KV cache.

Two models: the default small Qwen2 config with the shipped tokenizer (`assets/tokenizer/`), randomly
initialised; or `llm_path`, a local pretrained Qwen2 (e.g. Qwen2-0.5B, hidden 896) with its own tokenizer,
to which the observation and action tokens are added.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from cnav_sapien.constants import ACTION_TOKENS, CATEGORIES, OBSERVATION_TOKEN

from ..files import TOKENIZER_DIR
from ..goal_text import category_phrase
from ..tokenizer import NAV_SPECIAL_TOKENS, check_tokenizer, format_prompt, load_tokenizer
from .base import ActionDecoder, DecoderError

LLM_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}
WEIGHT_FILES = ("model.safetensors", "model.safetensors.index.json", "pytorch_model.bin",
                "pytorch_model.bin.index.json")


@dataclass(frozen=True)
class SmallLLMConfig:
    """The default small Qwen2 config (the shipped tokenizer sets the vocabulary)."""

    hidden_size: int = 256
    num_layers: int = 4
    num_heads: int = 4
    num_kv_heads: int = 2
    intermediate_size: int = 688
    max_positions: int = 2048


def load_pretrained_llm(path: str | Path):
    """(model, tokenizer) of a local causal LM directory, offline; one-line error if it holds no weights."""
    from transformers import AutoModelForCausalLM, AutoTokenizer

    path = Path(path)
    if not (path / "config.json").is_file() or not any((path / f).is_file() for f in WEIGHT_FILES):
        raise DecoderError(f"llm_path {str(path)!r} holds no model (expected config.json and one of: "
                           f"{', '.join(WEIGHT_FILES)})")
    tokenizer = AutoTokenizer.from_pretrained(str(path), local_files_only=True)
    missing = [t for t in NAV_SPECIAL_TOKENS if t not in tokenizer.get_vocab()]
    if missing:
        tokenizer.add_tokens(missing, special_tokens=True)
    model = AutoModelForCausalLM.from_pretrained(str(path), local_files_only=True)
    if len(tokenizer) > model.get_input_embeddings().weight.shape[0]:
        model.resize_token_embeddings(len(tokenizer))
    return model, tokenizer


def small_llm(tokenizer, config: SmallLLMConfig = SmallLLMConfig()):
    from transformers import Qwen2Config, Qwen2ForCausalLM

    qwen = Qwen2Config(
        vocab_size=len(tokenizer), hidden_size=config.hidden_size, intermediate_size=config.intermediate_size,
        num_hidden_layers=config.num_layers, num_attention_heads=config.num_heads,
        num_key_value_heads=config.num_kv_heads, max_position_embeddings=config.max_positions,
        tie_word_embeddings=True, pad_token_id=tokenizer.pad_token_id, eos_token_id=tokenizer.eos_token_id,
    )
    return Qwen2ForCausalLM(qwen)


@dataclass
class LLMState:
    """Rollout state: the KV cache (None before the first step) and the attention mask so far [B, L]."""

    cache: object = None
    attention: torch.Tensor | None = None


class LLMDecoder(ActionDecoder):
    """Qwen2 decoder over prompt + observation slots; `lm` is the `Qwen2ForCausalLM`, `obs_proj` maps h_t
    to the LM's hidden size (identity when equal, as for Qwen2-0.5B's 896 = 400+400+64+32)."""

    def __init__(self, feature_dim: int, *, llm_path: str | Path | None = None,
                 tokenizer_path: str | Path = TOKENIZER_DIR, small: SmallLLMConfig = SmallLLMConfig(),
                 dtype: str = "float32"):
        super().__init__()
        if dtype not in LLM_DTYPES:
            raise ValueError(f"unknown llm dtype {dtype!r} (expected one of: {', '.join(LLM_DTYPES)})")
        if llm_path:
            self.lm, self.tokenizer = load_pretrained_llm(llm_path)
        else:
            self.tokenizer = load_tokenizer(tokenizer_path)
            self.lm = small_llm(self.tokenizer, small)
        check_tokenizer(self.tokenizer)
        self.lm.to(LLM_DTYPES[dtype])
        self.feature_dim = feature_dim
        hidden = self.lm.config.hidden_size
        self.obs_proj = nn.Linear(feature_dim, hidden) if feature_dim != hidden else nn.Identity()
        self.obs_token_id = self.tokenizer.convert_tokens_to_ids(OBSERVATION_TOKEN)
        self.register_buffer("action_ids", torch.tensor(self.tokenizer.convert_tokens_to_ids(list(ACTION_TOKENS))),
                             persistent=False)
        pad = self.tokenizer.pad_token_id
        self.pad_id = pad if pad is not None else self.tokenizer.eos_token_id
        self.prompts = [self.tokenizer(format_prompt(category_phrase(c)), add_special_tokens=False)["input_ids"]
                        for c in CATEGORIES]

    def _prompt_batch(self, goals: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Left-padded prompt ids and attention mask [B, P] for goal category ids [B]."""
        rows = [self.prompts[int(g)] for g in goals.tolist()]
        width = max(len(r) for r in rows)
        ids = torch.full((len(rows), width), self.pad_id, dtype=torch.long)
        attention = torch.zeros(len(rows), width, dtype=torch.long)
        for i, r in enumerate(rows):
            ids[i, width - len(r):] = torch.tensor(r)
            attention[i, width - len(r):] = 1
        return ids.to(self.device), attention.to(self.device)

    def _embed(self, ids: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Token embeddings of `ids` with the observation slots' embeddings replaced by `obs` [B, n, H]."""
        embeds = self.lm.get_input_embeddings()(ids)
        slots = (ids == self.obs_token_id).unsqueeze(-1)
        return embeds.masked_scatter(slots, obs.to(embeds.dtype))

    def _run(self, embeds: torch.Tensor, attention: torch.Tensor, positions: torch.Tensor, cache) -> torch.Tensor:
        # positional arguments: the cache keyword is `past_key_values` in transformers 4 and `cache` in 5
        out = self.lm.model(None, attention, positions, cache, embeds, use_cache=cache is not None)
        return out.last_hidden_state

    def _action_logits(self, hidden: torch.Tensor) -> torch.Tensor:
        head = self.lm.get_output_embeddings()
        logits = hidden @ head.weight[self.action_ids].T
        if getattr(head, "bias", None) is not None:
            logits = logits + head.bias[self.action_ids]
        return logits.float()

    @staticmethod
    def _goals(obs: Mapping[str, torch.Tensor], batch_size: int) -> torch.Tensor:
        if "objectgoal" not in obs:
            raise DecoderError("the LLM decoder needs 'objectgoal' (the prompt names the goal)")
        goals = obs["objectgoal"]
        return goals.reshape(batch_size, -1)[:, 0]

    def forward(self, features: torch.Tensor, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        b, t, _ = features.shape
        prompt, prompt_attention = self._prompt_batch(self._goals(batch, b))
        slots = torch.full((b, t), self.obs_token_id, dtype=torch.long, device=features.device)
        ids = torch.cat([prompt, slots], dim=1)
        attention = torch.cat([prompt_attention, torch.ones_like(slots)], dim=1)
        positions = (attention.cumsum(-1) - 1).clamp(min=0)
        hidden = self._run(self._embed(ids, self.obs_proj(features)), attention, positions, None)
        return self._action_logits(hidden[:, prompt.shape[1]:])

    def initial_state(self, batch_size: int) -> LLMState:
        return LLMState()

    def step(self, feature: torch.Tensor, step_obs: Mapping[str, torch.Tensor], state: LLMState
             ) -> tuple[torch.Tensor, LLMState]:
        from transformers import DynamicCache

        b = feature.shape[0]
        obs = self.obs_proj(feature).unsqueeze(1)
        slot = torch.full((b, 1), self.obs_token_id, dtype=torch.long, device=feature.device)
        if state.cache is None:
            prompt, prompt_attention = self._prompt_batch(self._goals(step_obs, b))
            ids = torch.cat([prompt, slot], dim=1)
            attention = torch.cat([prompt_attention, torch.ones_like(slot)], dim=1)
            positions = (attention.cumsum(-1) - 1).clamp(min=0)
            cache = DynamicCache()
        else:
            ids, cache = slot, state.cache
            attention = torch.cat([state.attention, torch.ones_like(slot)], dim=1)
            positions = attention.sum(-1, keepdim=True) - 1
        hidden = self._run(self._embed(ids, obs), attention, positions, cache)
        return self._action_logits(hidden[:, -1]), LLMState(cache=cache, attention=attention)

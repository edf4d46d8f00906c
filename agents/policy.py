"""NavPolicy: encoder f and action decoder pi behind one interface, for all four architectures.

Training calls `forward(batch)` (or `encode` then `decode`); feature replay calls `decode` on stored
features h_t with a batch of just `mask`, `objectgoal`, `action`; rollout calls `initial_state` once per
episode batch and `act` per step. Continual strategies reach `policy.encoder` (distillation of its outputs)
and `policy.decoder` (LoRA on its linear layers).

Batch keys ([B, T] sequences; [B] for `act`): `rgb_feat` [.., Dv], `depth_feat` [.., Dd], `gps` [.., 2],
`compass` [.., 1], `prev_action` (0..5, NO_PREV_ACTION at t=0), `objectgoal` (index into CATEGORIES),
`mask` (valid steps, a prefix of each row), `action` (targets), and `bev_map` [.., C, S, S] for bev.

Rollout contract: the episodes of one `act` batch start together (one `initial_state`); a finished
episode's slot may keep stepping and its actions are ignored.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields

import torch
from torch import nn

from .bev_map import BEV_CHANNELS, BevConfig
from .decoders.base import ActionDecoder
from .encoder import MultimodalEncoder
from .hyperparams import PAPER
from .padding import pack, packable_mask, unpack


class PolicyError(ValueError):
    """A bad architecture name or policy configuration; the message names the value and the allowed ones."""


@dataclass(frozen=True)
class PolicyConfig:
    """Everything `make_policy` needs besides the arch name; JSON-serialisable (stored in checkpoints)."""

    rgb_dim: int = 512
    """size of the cached rgb_feat (512: small CNN; 1024: open_clip RN50)"""
    depth_dim: int = 128
    """size of the cached depth_feat"""
    goal_embedding: str = "text"
    """goal input of the non-LLM encoders: 'text' (cached name embeddings) or 'learned' (a table)"""
    goal_embeddings_path: str | None = None
    """name-embedding table; None: the shipped assets/goal_embeddings.pt"""
    rnn_hidden: int = 512
    rnn_layers: int = PAPER.lstm_layers
    d_model: int = 256
    """transformer / bev decoder width"""
    transformer_layers: int = PAPER.transformer_layers
    num_heads: int = 8
    ff_dim: int = 1024
    dropout: float = PAPER.transformer_dropout
    attention_dropout: float | None = None
    """dropout on the attention probabilities of the transformer / bev decoders while training (None: `dropout`,
    as torch's own transformer layers do; 0: torch's fused attention kernel, which takes no dropout: on this CPU
    ~4.5x faster attention and a ~1.3x faster bev epoch, docs/agents.md)"""
    feature_dropout: float = 0.0
    """dropout on the cached rgb / depth features inside the encoder (training only; 0: the paper's encoder)"""
    positions: str = "learned"
    """'learned' or 'sinusoidal' step positions"""
    max_len: int = 512
    """longest sequence the transformer / bev decoders take (episodes are at most 500 steps)"""
    bev_size: int = BevConfig.size
    """cells per side of the egocentric map (bev arch)"""
    bev_channels: int = len(BEV_CHANNELS)
    bev_dim: int = 128
    """size of the map encoding inside h_t (bev arch)"""
    llm_path: str | None = None
    """local pretrained Qwen2 directory (e.g. Qwen2-0.5B); None: the small config, randomly initialised"""
    llm_dtype: str = "float32"
    """'float32' or 'bfloat16' (the paper's precision) for the LLM"""
    llm_hidden: int = 256
    llm_layers: int = 4
    llm_heads: int = 4
    llm_kv_heads: int = 2
    llm_intermediate: int = 688
    tokenizer_path: str | None = None
    """tokenizer of the small LLM; None: the shipped assets/tokenizer/"""
    goal_cues: bool = False
    """add the frozen goal detector's answer for the goal category to h_t (`agents.goal_cues`; False: the
    paper's encoder). The detector comes from the backbones' folder when training starts and is stored in the
    checkpoint"""
    goal_cues_dim: int = 32
    """size of the projected goal cues inside h_t"""
    progress_loss: float = 0.0
    """weight of the auxiliary goal-proximity loss (`agents.bc.progress_loss`; 0: off, the paper's objective)"""
    progress_horizon: float = 5.0
    """steps over which the proximity target exp(-steps_to_stop / horizon) decays"""

    def __post_init__(self) -> None:
        if self.attention_dropout is not None and not 0.0 <= self.attention_dropout < 1.0:
            raise PolicyError(f"attention_dropout must be in [0, 1) or None (got {self.attention_dropout})")
        if self.progress_loss < 0 or self.progress_horizon <= 0:
            raise PolicyError(f"progress_loss must be >= 0 and progress_horizon > 0 (got {self.progress_loss}, "
                              f"{self.progress_horizon})")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping) -> PolicyConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise PolicyError(f"unknown policy config keys {unknown} (expected some of: {', '.join(sorted(known))})")
        return cls(**d)


class NavPolicy(nn.Module):
    """h_t = encoder(o_t); logits_t = decoder(h_1..t). See the module docstring for the batch keys.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from agents.registry import make_policy
        >>> policy = make_policy("rnn", PolicyConfig(rgb_dim=8, depth_dim=4, rnn_hidden=16)).eval()
        >>> step = TensorDict({"rgb_feat": torch.zeros(2, 8), "depth_feat": torch.zeros(2, 4),
        ...                    "gps": torch.zeros(2, 2), "compass": torch.zeros(2, 1),
        ...                    "prev_action": torch.full((2,), 6), "objectgoal": torch.zeros(2, dtype=torch.long)},
        ...                   batch_size=[2])
        >>> logits, state = policy.act(step, policy.initial_state(2))
        >>> logits.shape
        torch.Size([2, 6])
    """

    def __init__(self, arch: str, config: PolicyConfig, encoder: MultimodalEncoder, decoder: ActionDecoder):
        super().__init__()
        self.arch = arch
        self.config = config
        self.encoder = encoder
        self.decoder = decoder
        # Why a proximity head: a demonstration has one `stop` label but a proximity target at every frame, so
        # the encoder learns from all frames what "the goal is near" looks like; rollouts never read the head.
        self.progress_head = (nn.Sequential(nn.Linear(encoder.out_dim, 128), nn.ReLU(), nn.Linear(128, 1))
                              if config.progress_loss > 0 else None)

    @property
    def feature_dim(self) -> int:
        return self.encoder.out_dim

    def encode(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Features h [B, T, D] of the observations in `batch`. With a padded prefix `mask` the encoder runs on
        the valid steps only and the padded steps' features are zeros (`agents.padding`)."""
        lead = batch["rgb_feat"].shape[:-1]
        valid = packable_mask(batch.get("mask", None), lead)
        if valid is None:
            return self.encoder(batch)
        steps = {key: pack(value, valid) for key, value in batch.items()
                 if isinstance(value, torch.Tensor) and value.shape[:2] == valid.shape}
        return unpack(self.encoder(steps), valid)

    def decode(self, features: torch.Tensor, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Action logits [B, T, NUM_ACTIONS] from features [B, T, D] (stored ones included)."""
        return self.decoder(features, batch)

    def forward(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """{"features", "logits"} and, with `progress_loss` > 0, "progress_logit" [B, T] (goal proximity)."""
        features = self.encode(batch)
        out = {"features": features, "logits": self.decode(features, batch)}
        if self.progress_head is not None:
            out["progress_logit"] = self.progress_head(features.float()).squeeze(-1)
        return out

    def initial_state(self, batch_size: int) -> object:
        """The decoder state at the start of `batch_size` episodes (opaque; pass it back to `act`)."""
        return self.decoder.initial_state(batch_size)

    def act(self, step_obs: Mapping[str, torch.Tensor], state: object) -> tuple[torch.Tensor, object]:
        """Logits [B, NUM_ACTIONS] for one step of observations [B, ...] and the next state; in eval mode
        equal to `forward` on the whole sequence."""
        return self.decoder.step(self.encoder(step_obs), step_obs, state)

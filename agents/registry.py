"""`make_policy(arch, config)`: the one place that knows which encoder and decoder each arch uses.

| arch        | encoder parts (dims)                              | decoder                                  |
|-------------|---------------------------------------------------|------------------------------------------|
| rnn         | rgb 256, depth 128, pose 64, prev 32, goal 32     | 2-layer LSTM                             |
| transformer | same (512)                                        | 4-layer causal transformer               |
| bev         | same + egocentric map CNN (bev_dim)               | 4-layer causal transformer               |
| llm         | rgb 400, depth 400, pose 64, prev 32 (896)        | Qwen2 over prompt + observation slots    |
"""

from __future__ import annotations

from pathlib import Path

from .decoders.bev import BevDecoder
from .decoders.llm import LLMDecoder, SmallLLMConfig
from .decoders.rnn import RNNDecoder
from .decoders.transformer import TransformerDecoder
from .encoder import MultimodalEncoder
from .files import GOAL_EMBEDDINGS_PATH, TOKENIZER_DIR
from .goal_cues import GoalDetector, load_goal_detector
from .goal_text import load_goal_embeddings
from .hyperparams import PAPER
from .policy import NavPolicy, PolicyConfig, PolicyError

ARCHS: tuple[str, ...] = ("rnn", "transformer", "bev", "llm")


def check_arch(arch: str) -> str:
    if arch not in ARCHS:
        raise PolicyError(f"unknown arch {arch!r} (expected one of: {', '.join(ARCHS)})")
    return arch


def make_encoder(arch: str, config: PolicyConfig) -> MultimodalEncoder:
    """The arch's encoder; with `config.goal_cues` its goal detector is empty (unfitted) until
    `load_goal_cues` or a checkpoint's state dict fills it."""
    check_arch(arch)
    cues = dict(goal_detector=GoalDetector(config.rgb_dim, config.depth_dim) if config.goal_cues else None,
                cue_dim=config.goal_cues_dim)
    if arch == "llm":
        return MultimodalEncoder(rgb_dim=config.rgb_dim, depth_dim=config.depth_dim,
                                 proj_dims=PAPER.proj_dims_llm, goal=None, feature_dropout=config.feature_dropout,
                                 **cues)
    table = None
    if config.goal_embedding == "text":
        table = load_goal_embeddings(Path(config.goal_embeddings_path or GOAL_EMBEDDINGS_PATH))
    return MultimodalEncoder(
        rgb_dim=config.rgb_dim, depth_dim=config.depth_dim, proj_dims=PAPER.proj_dims,
        goal=config.goal_embedding, goal_table=table, bev_dim=config.bev_dim if arch == "bev" else 0,
        bev_channels=config.bev_channels, bev_size=config.bev_size, feature_dropout=config.feature_dropout,
        **cues,
    )


def load_goal_cues(policy: NavPolicy, backbones_dir: str | Path) -> NavPolicy:
    """Fill a fresh `goal_cues` policy's detector from the one fitted to the backbones in `backbones_dir`
    (hash-checked); a policy without goal cues is returned unchanged."""
    if policy.encoder.goal_detector is not None:
        policy.encoder.goal_detector.load_heads(load_goal_detector(backbones_dir))
    return policy


def make_policy(arch: str, config: PolicyConfig | None = None) -> NavPolicy:
    """A freshly initialised policy of `arch` (one of ARCHS) built from `config` (defaults: PolicyConfig())."""
    config = config or PolicyConfig()
    try:
        encoder = make_encoder(arch, config)
        d = encoder.out_dim
        if arch == "rnn":
            decoder = RNNDecoder(d, hidden=config.rnn_hidden, layers=config.rnn_layers)
        elif arch in ("transformer", "bev"):
            kwargs = dict(d_model=config.d_model, layers=config.transformer_layers, num_heads=config.num_heads,
                          ff_dim=config.ff_dim, dropout=config.dropout, attention_dropout=config.attention_dropout,
                          positions=config.positions, max_len=config.max_len)
            decoder = (BevDecoder(d, map_dim=config.bev_dim, **kwargs) if arch == "bev"
                       else TransformerDecoder(d, **kwargs))
        else:
            small = SmallLLMConfig(hidden_size=config.llm_hidden, num_layers=config.llm_layers,
                                   num_heads=config.llm_heads, num_kv_heads=config.llm_kv_heads,
                                   intermediate_size=config.llm_intermediate)
            decoder = LLMDecoder(d, llm_path=config.llm_path, small=small, dtype=config.llm_dtype,
                                 tokenizer_path=Path(config.tokenizer_path or TOKENIZER_DIR))
    except PolicyError:
        raise
    except ValueError as e:
        raise PolicyError(f"cannot build arch {arch!r}: {e}") from None
    return NavPolicy(arch, config, encoder, decoder)

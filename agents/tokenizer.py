"""The LLM decoder's prompt (paper appendix A) and the small tokenizer shipped in `assets/tokenizer/`.

Why a shipped tokenizer: the default LLM decoder is a small, randomly initialised Qwen2-architecture model
(no weights can be downloaded here); it needs a vocabulary that holds the chat markers, the observation
slot and the six action tokens as single tokens. A byte-level BPE trained on the prompt of every category
keeps the vocabulary small (512) and still encodes any object name (bytes are the fallback alphabet).
`scripts/build_agent_assets.py` rebuilds it deterministically. With `llm_path`, the pretrained model's own
tokenizer is used instead and the special tokens are added to it.

Examples:
    >>> from agents.tokenizer import format_prompt, load_tokenizer
    >>> tok = load_tokenizer()
    >>> ids = tok(format_prompt("chair"))["input_ids"]
    >>> tok.convert_ids_to_tokens(ids[0])
    '<|im_start|>'
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from cnav_sapien.constants import ACTION_TOKENS, CATEGORIES, OBSERVATION_TOKEN
from cnav_sapien.fileio import atomic_write_bytes

from .files import TOKENIZER_DIR
from .goal_text import category_phrase

PROMPT_TEMPLATE = (
    "<|im_start|>system\nYou are a smart navigation assistant.<|im_end|>\n"
    "<|im_start|>\nYour goal is to find the {object_name}. What is the next action?\n<|im_end|>"
)
END_OF_TEXT = "<|endoftext|>"
CHAT_TOKENS = ("<|im_start|>", "<|im_end|>")
# tokens the decoder relies on being single tokens (added to a pretrained tokenizer where missing)
NAV_SPECIAL_TOKENS: tuple[str, ...] = (OBSERVATION_TOKEN, *ACTION_TOKENS)
TOKENIZER_VOCAB_SIZE = 512


class TokenizerError(ValueError):
    """A tokenizer that is missing or lacks a token the LLM decoder needs."""


def format_prompt(object_name: str) -> str:
    """The paper's task prompt for one goal; `object_name` is a phrase ("chest of drawers")."""
    return PROMPT_TEMPLATE.format(object_name=object_name)


def tokenizer_corpus(categories: tuple[str, ...] = CATEGORIES) -> list[str]:
    phrases = [category_phrase(c) for c in categories]
    return [format_prompt(p) for p in phrases] + phrases + [" ".join(NAV_SPECIAL_TOKENS)]


def build_tokenizer(path: str | Path = TOKENIZER_DIR, *, vocab_size: int = TOKENIZER_VOCAB_SIZE) -> Path:
    """Train the byte-level BPE on `tokenizer_corpus()` and save it as a PreTrainedTokenizerFast at `path`."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        special_tokens=[END_OF_TEXT, *CHAT_TOKENS, *NAV_SPECIAL_TOKENS],
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
        show_progress=False,
    )
    tok.train_from_iterator(tokenizer_corpus(), trainer)
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, eos_token=END_OF_TEXT, pad_token=END_OF_TEXT)
    path = Path(path)
    with tempfile.TemporaryDirectory() as tmp:
        fast.save_pretrained(tmp)
        for f in sorted(Path(tmp).iterdir()):
            atomic_write_bytes(path / f.name, f.read_bytes())
    return path


def check_tokenizer(tokenizer) -> None:
    """Every chat marker, the observation slot and the action tokens must be single tokens."""
    for token in (*CHAT_TOKENS, *NAV_SPECIAL_TOKENS):
        ids = tokenizer.encode(token, add_special_tokens=False)
        if len(ids) != 1:
            raise TokenizerError(f"tokenizer encodes {token!r} as {len(ids)} tokens (expected 1)")


def load_tokenizer(path: str | Path = TOKENIZER_DIR):
    """The shipped tokenizer (a PreTrainedTokenizerFast), checked with `check_tokenizer`."""
    from transformers import PreTrainedTokenizerFast

    path = Path(path)
    if not (path / "tokenizer.json").is_file():
        raise TokenizerError(f"tokenizer {path} not found (rebuild: python scripts/build_agent_assets.py)")
    tokenizer = PreTrainedTokenizerFast.from_pretrained(str(path))
    check_tokenizer(tokenizer)
    return tokenizer

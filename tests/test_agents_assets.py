"""Shipped agent assets (tokenizer, goal-name embeddings) and the LLM decoder's prompt and model loading."""

from __future__ import annotations

import hashlib

import pytest
import torch

from agents.decoders.llm import small_llm
from agents.files import GOAL_EMBEDDINGS_PATH, TOKENIZER_DIR
from agents.goal_text import GoalTextError, category_phrase, load_goal_embeddings
from agents.policy import PolicyConfig, PolicyError
from agents.registry import make_policy
from agents.synthetic import random_batch
from agents.tokenizer import NAV_SPECIAL_TOKENS, build_tokenizer, format_prompt, load_tokenizer
from cnav_sapien.constants import ACTION_TOKENS, CATEGORIES, CATEGORY_IDS, OBSERVATION_TOKEN


def test_prompt_is_the_papers():
    assert format_prompt("chest of drawers") == (
        "<|im_start|>system\nYou are a smart navigation assistant.<|im_end|>\n"
        "<|im_start|>\nYour goal is to find the chest of drawers. What is the next action?\n<|im_end|>"
    )


def test_shipped_tokenizer_has_single_special_tokens_and_round_trips():
    tok = load_tokenizer()
    for token in ("<|im_start|>", "<|im_end|>", OBSERVATION_TOKEN, *ACTION_TOKENS):
        assert len(tok.encode(token, add_special_tokens=False)) == 1, token
    for category in CATEGORIES:
        text = format_prompt(category_phrase(category))
        assert tok.decode(tok(text, add_special_tokens=False)["input_ids"]) == text
    unseen = "a zebra-striped ottoman"  # open-world names fall back to bytes
    assert tok.decode(tok(unseen, add_special_tokens=False)["input_ids"]) == unseen


def test_shipped_tokenizer_is_what_the_build_produces(tmp_path):
    build_tokenizer(tmp_path)
    for name in ("tokenizer.json",):
        assert hashlib.sha256((tmp_path / name).read_bytes()).digest() == \
            hashlib.sha256((TOKENIZER_DIR / name).read_bytes()).digest()


def test_goal_embeddings_table():
    table = load_goal_embeddings()
    assert table.shape == (len(CATEGORIES), 384)
    torch.testing.assert_close(table.norm(dim=1), torch.ones(len(CATEGORIES)))
    cos = table @ table.T
    sofa = CATEGORY_IDS["sofa"]
    assert cos[sofa, CATEGORY_IDS["seating"]] > cos[sofa, CATEGORY_IDS["toilet"]]
    stored = torch.load(GOAL_EMBEDDINGS_PATH, weights_only=True)
    assert stored["categories"] == list(CATEGORIES) and stored["phrases"][3] == "chest of drawers"


def test_goal_embeddings_refuse_unknown_categories():
    with pytest.raises(GoalTextError, match="lack categories \\['spaceship'\\]"):
        load_goal_embeddings(categories=("sofa", "spaceship"))


def test_llm_path_loads_a_local_qwen2_with_its_own_tokenizer(tmp_path):
    """A small Qwen2 saved with save_pretrained stands in for Qwen2-0.5B (same loading code)."""
    tok = load_tokenizer()
    base = small_llm(tok)
    base.save_pretrained(tmp_path)
    tok.save_pretrained(tmp_path)
    config = PolicyConfig(llm_path=str(tmp_path), llm_dtype="bfloat16")
    policy = make_policy("llm", config).eval()
    assert next(policy.decoder.lm.parameters()).dtype == torch.bfloat16
    for token in NAV_SPECIAL_TOKENS:
        assert token in policy.decoder.tokenizer.get_vocab()
    batch = random_batch("llm", config, batch_size=2, steps=3)
    with torch.no_grad():
        logits = policy(batch)["logits"]
    assert logits.shape == (2, 3, 6) and logits.dtype == torch.float32


def test_llm_path_without_weights_is_one_clear_line(tmp_path):
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(PolicyError) as e:
        make_policy("llm", PolicyConfig(llm_path=str(tmp_path)))
    message = str(e.value)
    assert "holds no model" in message and str(tmp_path) in message and "\n" not in message

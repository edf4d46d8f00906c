"""Rebuild the agents' shipped assets: the LLM tokenizer (assets/tokenizer/) and the goal-name embeddings
(assets/goal_embeddings.pt). Both are deterministic; run after changing the categories or the prompt.

    python scripts/build_agent_assets.py                 # both
    python scripts/build_agent_assets.py --what tokenizer
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import tyro

from agents.files import GOAL_EMBEDDINGS_PATH, TOKENIZER_DIR
from agents.goal_text import build_goal_embeddings
from agents.tokenizer import build_tokenizer


@dataclass
class Args:
    what: Literal["all", "tokenizer", "goal-embeddings"] = "all"
    """which asset to rebuild"""
    tokenizer_dir: Path = TOKENIZER_DIR
    """where the tokenizer goes"""
    goal_embeddings: Path = GOAL_EMBEDDINGS_PATH
    """where the goal-name embedding table goes"""


def main(args: Args) -> None:
    if args.what in ("all", "tokenizer"):
        print(f"tokenizer -> {build_tokenizer(args.tokenizer_dir)}")
    if args.what in ("all", "goal-embeddings"):
        print(f"goal embeddings -> {build_goal_embeddings(args.goal_embeddings)}")


if __name__ == "__main__":
    main(tyro.cli(Args))

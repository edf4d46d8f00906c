"""Where the agents' shipped assets live, and the atomic, hashed writes every agent artefact goes through.

Why one module: tokenizer, goal-name embeddings, backbone weights and policy checkpoints are all written
atomically (temp file + rename) so an interrupted run never leaves a half-written file, and all are checked
by sha256 when read back.
"""

from __future__ import annotations

import hashlib
import io
from pathlib import Path

import torch

from cnav_sapien.fileio import atomic_write_bytes

ASSETS_DIR = Path(__file__).resolve().parent.parent / "assets"
TOKENIZER_DIR = ASSETS_DIR / "tokenizer"
GOAL_EMBEDDINGS_PATH = ASSETS_DIR / "goal_embeddings.pt"


def atomic_torch_save(obj: object, path: str | Path) -> None:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    atomic_write_bytes(path, buffer.getvalue())


def state_dict_digest(state_dict: dict[str, torch.Tensor]) -> str:
    """sha256 over names, dtypes, shapes and bytes of a state dict, in key order (format-independent)."""
    h = hashlib.sha256()
    for name in sorted(state_dict):
        tensor = state_dict[name].detach().cpu().contiguous()
        h.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        h.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()

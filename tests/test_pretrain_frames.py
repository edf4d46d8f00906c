"""Labelled pretraining frames: per-category visibility, distance and image bands agree with each other."""

from __future__ import annotations

import torch

from cnav_sapien.constants import NUM_CATEGORIES
from cnav_sapien.pretrain_frames import render_pretrain_frames
from cnav_sapien.splits import HOUSE_SEED_RANGES


def test_tiny_pretrain_frames_labels_are_consistent():
    data = render_pretrain_frames("tiny", 12, per_category=1, every=1, min_pixels=40, columns=4)
    n = 12
    assert data["rgb"].shape == (n, 128, 128, 3) and data["rgb"].dtype == torch.uint8
    assert data["depth"].shape == (n, 128, 128, 1) and data["depth"].dtype == torch.float16
    assert data["visible"].shape == (n, NUM_CATEGORIES) and data["distance"].shape == (n, NUM_CATEGORIES)
    assert data["columns"].shape == (n, NUM_CATEGORIES, 4)
    assert torch.equal(data["visible"], torch.isfinite(data["distance"]))  # a distance exactly where visible
    assert not (data["columns"].any(-1) & ~data["visible"]).any()  # bands only for visible categories
    assert (data["distance"][data["visible"]] > 0).all()
    low, high = HOUSE_SEED_RANGES["pretrain"]
    assert all(low <= int(s) < high for s in data["house_seed"])


def test_houses_override_spreads_episodes_over_more_pretraining_houses():
    """`houses=N` renders from N pretraining houses instead of the preset's; a frames cache of other houses
    is not reused."""
    from agents.pretrain import _cache_matches_houses
    from cnav_sapien.pretrain_frames import pretrain_episodes
    from cnav_sapien.splits import house_seed

    default = {e.house_seed for e in pretrain_episodes("tiny", 2)}
    more = {e.house_seed for e in pretrain_episodes("tiny", 2, houses=4)}
    assert default <= {house_seed("pretrain", i) for i in range(2)}
    assert more <= {house_seed("pretrain", i) for i in range(4)} and len(more) > len(default)
    seeds = torch.tensor(sorted(default))
    assert _cache_matches_houses(seeds, "tiny", None) and not _cache_matches_houses(seeds, "tiny", 8)

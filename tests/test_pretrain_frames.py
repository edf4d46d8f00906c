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

"""scripts/bench_encode.py's measurement runs and reports what it promises (no speed is asserted here)."""

from __future__ import annotations

import pytest

from agents.backbones import small_backbones
from agents.bench import bench_encoders

pytestmark = pytest.mark.usefixtures("one_thread")


def test_bench_encoders_reports_rates_and_ratio():
    result = bench_encoders({"small": small_backbones(), "absent": None}, frames=8, threads=(1,), repeats=1)
    assert result["frames"] == 8 and result["image_size"] == [128, 128]
    assert result["raw_render_per_s"] > 0
    assert set(result) == {"frames", "image_size", "raw_render_per_s", "small"}
    assert result["small"]["threads_1"] > 0 and result["small"]["ratio_1_thread"] > 0

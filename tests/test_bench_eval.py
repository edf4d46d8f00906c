"""scripts/bench_eval.py's measurement: the closed loop's time split by phase adds up to its wall time."""

from __future__ import annotations

import pytest

from agents.baselines import ForwardUntilBlockedPolicy
from agents.bench import bench_closed_loop
from agents.evaluation.rollout import TIMING_PHASES


def test_closed_loop_timing_adds_up_and_the_ratio_is_against_render():
    out = bench_closed_loop(ForwardUntilBlockedPolicy(stop_after=12), None, preset="tiny", episodes=2,
                            max_steps=12, render_steps=5)
    assert out["episodes"] == 2 and out["steps"] == 2 * 12  # max_steps ends each episode before its stop
    phases = out["timing_s"]
    assert set(phases) == {*TIMING_PHASES, "other"}
    assert sum(phases.values()) == pytest.approx(out["seconds"], abs=0.05)
    assert phases["env_step"] > 0 and phases["reset"] > 0 and phases["encode"] == 0.0  # no backbones needed
    assert out["encode_per_s"] is None
    assert out["render_encode_per_s"] == pytest.approx(out["raw_render_per_s"], rel=0.01)
    assert out["ratio"] == pytest.approx(out["closed_loop_steps_per_s"] / out["render_encode_per_s"], rel=0.02)

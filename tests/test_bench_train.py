"""bench_train: FLOPs per frame (counter + analytic LSTM), MFU arithmetic, and the script's JSON."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import torch
from torch import nn

from agents.flops import count_flops, lstm_flops_per_step, policy_flops_per_frame, uncounted_lstm_flops_per_step
from agents.policy import PolicyConfig
from agents.registry import ARCHS, make_policy
from agents.synthetic import random_batch

ROOT = Path(__file__).resolve().parent.parent
KEYS = {"train_frames_per_s", "rollout_steps_per_s", "rollout_steps_per_s_b8", "mfu", "forward_flops_per_frame",
        "train_flops_per_frame", "parameters"}


def test_linear_and_attention_flops_are_counted():
    assert count_flops(lambda: nn.Linear(8, 4)(torch.zeros(3, 8))) == 2 * 3 * 8 * 4
    q = torch.zeros(1, 2, 5, 4)
    with torch.no_grad():  # the CPU flash kernel, which torch's counter has no formula for
        flops = count_flops(lambda: torch.nn.functional.scaled_dot_product_attention(q, q, q, is_causal=True))
    assert flops == 2 * (2 * 1 * 2 * 5 * 5 * 4)


def test_lstm_flops_are_added_analytically():
    lstm = nn.LSTM(8, 16, num_layers=2)
    assert lstm_flops_per_step(lstm) == 2 * 4 * 16 * (8 + 16) + 2 * 4 * 16 * (16 + 16)
    assert uncounted_lstm_flops_per_step(lstm) in (0, lstm_flops_per_step(lstm))
    policy = make_policy("rnn", PolicyConfig(rgb_dim=8, depth_dim=4, rnn_hidden=16))
    flops = policy_flops_per_frame(policy, random_batch("rnn", policy.config, batch_size=2, steps=3))
    assert flops["forward"] >= lstm_flops_per_step(policy.decoder.lstm)
    assert 2.5 < flops["train"] / flops["forward"] < 3.5


def test_bench_script_prints_json_with_the_keys():
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "bench_train.py"), "--batch-size", "2", "--steps", "4",
         "--warmup", "0", "--timed", "1", "--rollout-steps", "2", "--matmul-n", "128", "--json"],
        capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(proc.stdout.strip().splitlines()[-1])
    assert set(ARCHS) <= set(doc) and doc["matmul_gflops"] > 0 and doc["batch"] == [2, 4]
    for arch in ARCHS:
        assert KEYS <= set(doc[arch]), arch
        assert doc[arch]["train_frames_per_s"] > 0 and doc[arch]["mfu"] > 0


def test_bench_script_refuses_unknown_arch():
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "bench_train.py"), "--archs", "rnnn"],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 2 and proc.stderr.strip() == (
        "error: unknown arch 'rnnn' (expected one of: rnn, transformer, bev, llm)")


def test_bench_script_times_a_checkpoint_with_its_own_dims(tmp_path):
    """`--checkpoint`: the trained policy is timed (its arch and its parameter count, here a non-default
    rgb_dim and map size), not a default config of `--archs`."""
    from agents.bc import save_policy

    config = PolicyConfig(rgb_dim=24, depth_dim=8, d_model=32, ff_dim=64, num_heads=2, bev_size=16, bev_dim=16)
    policy = make_policy("bev", config)
    path = save_policy(tmp_path / "policy.pt", policy)
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "bench_train.py"), "--checkpoint", str(path), "--archs", "rnn",
         "--batch-size", "2", "--steps", "4", "--warmup", "0", "--timed", "1", "--rollout-steps", "2",
         "--matmul-n", "128", "--json"], capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(proc.stdout.strip().splitlines()[-1])
    assert "rnn" not in doc and doc["bev"]["parameters"] == sum(p.numel() for p in policy.parameters())
    assert doc["bev"]["parameters"] != sum(p.numel() for p in make_policy("bev", PolicyConfig()).parameters())


def test_padded_batches_have_the_asked_valid_share_and_bad_shares_are_refused():
    """`--valid-fraction`: the rows fall linearly from the full length, about that share of the steps is
    valid, the batch's padded length stays `steps`; a share outside [0.5, 1] is one line."""
    from agents.flops import padded_lengths

    lengths = padded_lengths(32, 100, 0.8)
    assert int(lengths.max()) == 100 and abs(float(lengths.float().mean()) / 100 - 0.8) < 0.01
    assert (lengths[:-1] >= lengths[1:]).all() and padded_lengths(1, 7, 0.6).tolist() == [7]
    assert (padded_lengths(4, 9, 1.0) == 9).all()
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "bench_train.py"), "--valid-fraction", "0.3"],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode != 0 and proc.stderr.strip().splitlines()[-1] == (
        "error: valid_fraction must be in [0.5, 1] (got 0.3)")


def test_bench_script_times_another_attention_dropout(tmp_path):
    """`--attention-dropout`: a checkpoint's attention modules are timed with the given rate (the JSON says
    which); a rate outside [0, 1) is refused in one line."""
    from agents.bc import save_policy

    policy = make_policy("bev", PolicyConfig(rgb_dim=24, depth_dim=8, d_model=32, ff_dim=64, num_heads=2,
                                             bev_size=16, bev_dim=16))
    path = save_policy(tmp_path / "policy.pt", policy)
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "bench_train.py"), "--checkpoint", str(path),
         "--attention-dropout", "0", "--valid-fraction", "0.75", "--batch-size", "4", "--steps", "4",
         "--warmup", "0", "--timed", "1", "--rollout-steps", "2", "--matmul-n", "128", "--json"],
        capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads(proc.stdout.strip().splitlines()[-1])
    assert doc["attention_dropout"] == 0.0 and doc["valid_fraction"] == 0.75 and doc["bev"]["train_frames_per_s"] > 0
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "bench_train.py"), "--attention-dropout", "1"],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode != 0 and proc.stderr.strip().splitlines()[-1].startswith(
        "error: attention_dropout must be in [0, 1)")

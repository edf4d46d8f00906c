"""Model FLOPs per trained frame, training and rollout throughput, and model FLOPs utilisation (MFU).

FLOPs are measured on the real graph with `torch.utils.flop_counter.FlopCounterMode` (matmuls,
convolutions, attention; elementwise ops, norms and the optimiser are not counted, as is usual for MFU):
`forward` is one forward pass, `train` one forward + backward pass (counted, not assumed to be 3x),
both divided by the frames (B x T steps) of the batch. Two gaps of the counter are filled:

- CPU attention kernels (`_scaled_dot_product_flash_attention_for_cpu` and its backward) have no formula
  in torch; `ATTENTION_FLOPS` supplies the standard one (2 matmuls forward, 4 backward);
- `nn.LSTM` on CPU runs as one fused kernel the counter does not see; its FLOPs are added analytically
  (per layer and step 2 * 4h * (in + h) forward, twice that backward) when the counter misses them.

MFU = train FLOPs per frame x trained frames/s / FLOP/s of a dense fp32 `torch.mm` (n x n, best of a few)
measured in the same process with the same number of threads, so a loaded machine slows both sides.

Examples:
    >>> from agents.flops import policy_flops_per_frame
    >>> from agents.policy import PolicyConfig
    >>> from agents.registry import make_policy
    >>> from agents.synthetic import random_batch
    >>> policy = make_policy("rnn", PolicyConfig(rgb_dim=8, depth_dim=4, rnn_hidden=16))
    >>> flops = policy_flops_per_frame(policy, random_batch("rnn", policy.config, batch_size=2, steps=4))
    >>> flops["train"] > flops["forward"] > 0
    True
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from .bc import bc_loss, make_optimizer
from .policy import NavPolicy, PolicyConfig
from .registry import ARCHS, check_arch, make_policy
from .synthetic import random_batch

aten = torch.ops.aten


def _attention_flops(query_shape, key_shape, value_shape) -> int:
    b, h, s_q, d_q = query_shape
    s_k, d_v = key_shape[-2], value_shape[-1]
    return 2 * b * h * s_q * s_k * d_q + 2 * b * h * s_q * s_k * d_v


def _cpu_sdpa_flops(query, key, value, *args, out_shape=None, **kwargs) -> int:
    """FlopCounterMode passes shapes (not tensors) to custom formulas."""
    return _attention_flops(query, key, value)


def _cpu_sdpa_backward_flops(grad_out, query, key, value, *args, out_shape=None, **kwargs) -> int:
    return 2 * _attention_flops(query, key, value)


ATTENTION_FLOPS: dict[Any, Callable[..., int]] = {}
if hasattr(aten, "_scaled_dot_product_flash_attention_for_cpu"):
    ATTENTION_FLOPS[aten._scaled_dot_product_flash_attention_for_cpu] = _cpu_sdpa_flops
    ATTENTION_FLOPS[aten._scaled_dot_product_flash_attention_for_cpu_backward] = _cpu_sdpa_backward_flops


def count_flops(fn: Callable[[], Any]) -> int:
    """FLOPs of the matmuls, convolutions and attention `fn()` runs (FlopCounterMode + CPU attention)."""
    with FlopCounterMode(display=False, custom_mapping=ATTENTION_FLOPS) as counter:
        fn()
    return int(counter.get_total_flops())


def lstm_flops_per_step(lstm: nn.LSTM) -> int:
    """Forward FLOPs of one time step of one sequence: the gate matmuls 2 * 4h * (in + h) per layer."""
    h, total, size_in = lstm.hidden_size, 0, lstm.input_size
    directions = 2 if lstm.bidirectional else 1
    for _ in range(lstm.num_layers):
        total += directions * 2 * 4 * h * (size_in + h)
        size_in = h * directions
    return total


def uncounted_lstm_flops_per_step(model: nn.Module) -> int:
    """Analytic forward FLOPs per step of the `nn.LSTM`s in `model` that FlopCounterMode does not see."""
    missing = 0
    for lstm in (m for m in model.modules() if isinstance(m, nn.LSTM)):
        param = next(lstm.parameters())
        x = torch.zeros(1, 2, lstm.input_size, dtype=param.dtype, device=param.device)
        with torch.no_grad():
            seen = count_flops(lambda lstm=lstm, x=x: lstm(x)) / 2
        if seen < 0.5 * lstm_flops_per_step(lstm):
            missing += lstm_flops_per_step(lstm)
    return missing


def policy_flops_per_frame(policy: NavPolicy, batch) -> dict[str, float]:
    """{"forward", "train"}: FLOPs per frame of `policy(batch)` and of forward + backward of the BC loss."""
    frames = int(batch["mask"].numel())
    was_training = policy.training
    policy.eval()
    with torch.no_grad():
        forward = count_flops(lambda: policy(batch))

    def train_step() -> None:
        out = policy(batch)
        bc_loss(out["logits"], batch["action"], batch["mask"]).backward()

    policy.train()
    train = count_flops(train_step)
    policy.zero_grad(set_to_none=True)
    policy.train(was_training)
    lstm = uncounted_lstm_flops_per_step(policy)
    return {"forward": forward / frames + lstm, "train": train / frames + 3 * lstm}


def matmul_flops_per_s(n: int = 2048, repeats: int = 5) -> float:
    """FLOP/s of a dense fp32 n x n x n `torch.mm` (2 n^3 FLOPs), best of `repeats` after one warm-up."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        torch.mm(a, b)
        best = min(best, time.perf_counter() - t)
    return 2 * n ** 3 / best


def _timed(fn: Callable[[], Any], warmup: int, timed: int) -> list[float]:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(timed):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return times


def train_rate(policy: NavPolicy, batch, *, warmup: int = 3, timed: int = 10) -> dict[str, float]:
    """Seconds of one BC training step (forward, backward, AdamW of `make_optimizer`): best and median."""
    optimizer = make_optimizer(policy)
    policy.train()

    def step() -> None:
        out = policy(batch)
        loss = bc_loss(out["logits"], batch["action"], batch["mask"])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    times = sorted(_timed(step, warmup, timed))
    return {"best_s": times[0], "median_s": times[len(times) // 2]}


def rollout_rate(policy: NavPolicy, batch_size: int, *, steps: int = 64, warmup: int = 4, seed: int = 0) -> float:
    """`act` calls per second for `batch_size` episodes over their first `steps` steps (eval mode, no grad;
    the KV cache / recurrent state grows as in a rollout). Backbones and the BEV mapper are not included."""
    policy.eval()
    data = random_batch(policy.arch, policy.config, batch_size=batch_size, steps=steps, seed=seed)
    with torch.inference_mode():
        for _ in range(warmup):
            state = policy.initial_state(batch_size)
            for t in range(min(steps, 4)):
                _, state = policy.act(data[:, t], state)
        state = policy.initial_state(batch_size)
        start = time.perf_counter()
        for t in range(steps):
            _, state = policy.act(data[:, t], state)
        seconds = time.perf_counter() - start
    return steps / seconds


def padded_lengths(batch_size: int, steps: int, valid_fraction: float) -> torch.Tensor:
    """Row lengths [batch_size] from `steps` (the longest row sets the padded length) falling linearly so that
    about `valid_fraction` (0.5 .. 1) of the batch's steps are valid."""
    if not 0.5 <= valid_fraction <= 1.0:
        raise ValueError(f"valid_fraction must be in [0.5, 1] (got {valid_fraction})")
    drop = torch.linspace(0.0, 2.0 * (1.0 - valid_fraction), batch_size) if batch_size > 1 else torch.zeros(1)
    return (steps * (1.0 - drop)).round().long().clamp(1, steps)


def bench_arch(arch: str, config: PolicyConfig | None = None, *, batch_size: int = 32, steps: int = 64,
               warmup: int = 3, timed: int = 10, rollout_steps: int = 64, matmul_flops: float | None = None,
               seed: int = 0, policy: NavPolicy | None = None, valid_fraction: float = 1.0) -> dict[str, Any]:
    """Training frames/s, rollout steps/s (batch 1 and 8), FLOPs per frame and MFU of one arch: a fresh
    policy of `config`, or `policy` itself (e.g. a trained checkpoint: its dims, goal cues and detector are
    what a real run trains; it is trained on by the benchmark).

    `valid_fraction` < 1 right-pads the training batch as a length bucket of real demonstrations is (row
    lengths falling linearly from `steps`; `padded_lengths`), and frames/s counts the valid frames only: what
    padding costs, and what skipping it in the per-step layers (`agents.padding`) gains."""
    check_arch(arch)
    torch.manual_seed(seed)
    if policy is None:
        policy = make_policy(arch, config or PolicyConfig())
    elif policy.arch != arch:
        raise ValueError(f"the given policy is a {policy.arch}, not a {arch}")
    flops = policy_flops_per_frame(policy, random_batch(arch, policy.config, batch_size=2, steps=steps, seed=seed))
    batch = random_batch(arch, policy.config, batch_size=batch_size, steps=steps, seed=seed,
                         lengths=padded_lengths(batch_size, steps, valid_fraction))
    train = train_rate(policy, batch, warmup=warmup, timed=timed)
    frames = int(batch["mask"].sum())
    matmul_flops = matmul_flops if matmul_flops is not None else matmul_flops_per_s()
    fps = frames / train["best_s"]
    return {
        "parameters": sum(p.numel() for p in policy.parameters()),
        "train_frames_per_s": fps,
        "train_frames_per_s_median": frames / train["median_s"],
        "train_steps_per_s": 1.0 / train["best_s"],
        "rollout_steps_per_s": rollout_rate(policy, 1, steps=rollout_steps, seed=seed),
        "rollout_steps_per_s_b8": 8 * rollout_rate(policy, 8, steps=rollout_steps, seed=seed),
        "forward_flops_per_frame": flops["forward"],
        "train_flops_per_frame": flops["train"],
        "mfu": flops["train"] * fps / matmul_flops,
    }


def bench_train(archs: Sequence[str] = ARCHS, *, batch_size: int = 32, steps: int = 64, warmup: int = 3,
                timed: int = 10, rollout_steps: int = 64, threads: int | None = 1, matmul_n: int = 2048,
                config: PolicyConfig | None = None, seed: int = 0,
                policy: NavPolicy | None = None, valid_fraction: float = 1.0) -> dict[str, Any]:
    """`bench_arch` for each arch with the default (paper-size) configs, or for `policy` alone (`archs` must
    then be its arch), plus the matmul reference.

    `threads`: torch intra-op threads for the whole benchmark (None: leave torch's setting). The matmul
    rate is measured before and after the archs and the better of the two is the MFU denominator.
    Returns {arch: {...}, ..., "matmul_gflops", "threads", "batch": [batch_size, steps]}.
    """
    previous = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        matmul = matmul_flops_per_s(matmul_n)
        out: dict[str, Any] = {}
        for arch in archs:
            out[arch] = bench_arch(arch, config, batch_size=batch_size, steps=steps, warmup=warmup, timed=timed,
                                   rollout_steps=rollout_steps, matmul_flops=matmul, seed=seed, policy=policy,
                                   valid_fraction=valid_fraction)
        after = matmul_flops_per_s(matmul_n)
        if after > matmul:
            for arch in archs:
                out[arch]["mfu"] *= matmul / after
            matmul = after
        out.update({"matmul_gflops": matmul / 1e9, "threads": torch.get_num_threads(),
                    "batch": [batch_size, steps], "valid_fraction": valid_fraction})
        return out
    finally:
        torch.set_num_threads(previous)

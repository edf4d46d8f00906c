"""Training frames/s, rollout steps/s and MFU of the four policy archs on cached-feature-shaped batches.

    python scripts/bench_train.py --json
    python scripts/bench_train.py --archs transformer --threads 2
    python scripts/bench_train.py --archs bev --valid-fraction 0.8   # a padded batch, as stage 2 of `small`
    python scripts/bench_train.py --archs bev --attention-dropout 0  # attention on torch's fused kernel
    python scripts/bench_train.py --steps 200 --threads 2 \
        --checkpoint benchmarks/stage1/bev_effnet_search_cues_dagger2_sample_gate03_s0_eval/policy.pt

`--checkpoint` times the policy a real run trains (its arch, input dims, goal cues, weights) instead of the
paper-size default configs, so that a speed change to that model is measured on it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import tyro

from cnav_sapien.cli import run_cli


@dataclass
class Args:
    archs: tuple[str, ...] = ("rnn", "transformer", "bev", "llm")
    """archs to benchmark (default configs: the paper's dims, the small LLM)"""
    batch_size: int = 32
    """sequences per training batch"""
    steps: int = 64
    """steps per sequence (frames per batch = batch_size x steps)"""
    warmup: int = 3
    """untimed training steps first"""
    timed: int = 10
    """timed training steps (best and median reported)"""
    rollout_steps: int = 64
    """act calls timed per rollout measurement"""
    threads: int = 1
    """torch intra-op threads (0: leave torch's default)"""
    matmul_n: int = 2048
    """size of the reference fp32 matmul"""
    seed: int = 0
    """seed of the weights and the random batches"""
    attention_dropout: float | None = None
    """time this dropout on the attention probabilities instead of the policy's own (transformer / bev; 0:
    torch's fused kernel, the speed lever of docs/agents.md; None: the config's or checkpoint's)"""
    valid_fraction: float = 1.0
    """share of the training batch's steps that are valid (0.5 .. 1; stage 2 of `small`: ~0.8); the rest is
    right padding, which the transformer / bev layers skip (agents/padding.py); frames/s counts valid frames"""
    checkpoint: str | None = None
    """time this trained policy (scripts/train_policy.py or dagger.py writes one) instead of --archs' defaults"""
    json: bool = False
    """print one JSON object instead of a table"""


def main(args: Args) -> None:
    from agents.flops import bench_train
    from agents.registry import check_arch

    policy = None
    if args.checkpoint is not None:
        from agents.bc import load_policy

        policy = load_policy(args.checkpoint)
        args.archs = (policy.arch,)
    for arch in args.archs:
        check_arch(arch)
    config = None
    if args.attention_dropout is not None:
        from agents.decoders.transformer import CausalSelfAttention
        from agents.policy import PolicyConfig

        config = PolicyConfig(attention_dropout=args.attention_dropout)  # checks the value, one line
        for module in policy.modules() if policy is not None else ():
            if isinstance(module, CausalSelfAttention):
                module.dropout = args.attention_dropout
    if min(args.batch_size, args.steps, args.timed, args.rollout_steps, args.matmul_n) < 1 or args.warmup < 0:
        raise ValueError("batch_size, steps, timed, rollout_steps and matmul_n must be >= 1, warmup >= 0")
    result = bench_train(args.archs, batch_size=args.batch_size, steps=args.steps, warmup=args.warmup,
                         timed=args.timed, rollout_steps=args.rollout_steps, threads=args.threads or None,
                         matmul_n=args.matmul_n, seed=args.seed, policy=policy, config=config,
                         valid_fraction=args.valid_fraction)
    result["attention_dropout"] = args.attention_dropout
    if args.json:
        print(json.dumps(result))
        return
    print(f"{'arch':<12}{'params':>10}{'train fr/s':>12}{'fwd MFLOP/fr':>14}{'train MFLOP/fr':>16}"
          f"{'act/s b1':>10}{'steps/s b8':>12}{'mfu':>7}")
    for arch in args.archs:
        r = result[arch]
        print(f"{arch:<12}{r['parameters'] / 1e6:>9.2f}M{r['train_frames_per_s']:>12.0f}"
              f"{r['forward_flops_per_frame'] / 1e6:>14.2f}{r['train_flops_per_frame'] / 1e6:>16.2f}"
              f"{r['rollout_steps_per_s']:>10.0f}{r['rollout_steps_per_s_b8']:>12.0f}{r['mfu']:>7.2f}")
    print(f"matmul {args.matmul_n}^3 fp32: {result['matmul_gflops']:.1f} GFLOP/s on {result['threads']} thread(s)")


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

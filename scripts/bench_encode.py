"""Frozen-encoder frames/s (one and two torch threads) next to the raw render rate of the same process.

    LP_NUM_THREADS=1 python scripts/bench_encode.py --json

Backbones timed: the EfficientNet-Lite0 folder with onnxruntime (the default where installed) and with torch
(channels-last, and channels-first for comparison), and the small CNNs. Target: the default backbone's
one-thread rate >= 0.6 x the raw render rate.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import tyro

from cnav_sapien.cli import run_cli


@dataclass
class Args:
    efficientnet: Path = Path("assets/backbones_efficientnet")
    """EfficientNet backbones folder"""
    small: Path = Path("assets/backbones")
    """small CNN backbones folder"""
    frames: int = 128
    """rendered frames encoded per timing"""
    repeats: int = 3
    """timings per rate (median)"""
    json: bool = False
    """print one JSON object"""


def main(args: Args) -> None:
    import torch

    from agents.backbones import load_backbones
    from agents.bench import bench_encoders, efficientnet_variant

    efficientnet = load_backbones(args.efficientnet)
    result = bench_encoders({
        "efficientnet_onnxruntime": efficientnet_variant(efficientnet, "onnxruntime"),
        "efficientnet_torch_channels_last": efficientnet_variant(efficientnet, "torch"),
        "efficientnet_torch_channels_first": efficientnet_variant(efficientnet, "torch", torch.contiguous_format),
        "small_cnn": load_backbones(args.small)}, frames=args.frames, repeats=args.repeats)
    if args.json:
        print(json.dumps(result))
        return
    print(f"raw render: {result.pop('raw_render_per_s')} frames/s")
    for name, entry in result.items():
        if isinstance(entry, dict):
            print(f"{name:30s} " + "  ".join(f"{k} {v}" for k, v in entry.items()))


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

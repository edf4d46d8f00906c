"""The demonstration merge's time and peak disk use, on synthetic chunks of real frame size.

    python scripts/bench_merge.py --json

Writes `--trajectories` shuffled trajectories of `--length` frames (128 px RGB uint8 + float32 depth, the
demonstrations' frame) through `StageStore` in chunks, then times `StageStore.finalize` while polling the
allocated bytes of the stage folder. Target: peak <= chunks + one chunk (the merge streams; a copy-then-delete
merge peaks at two copies). The folder is removed afterwards.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import tyro

from cnav_sapien.cli import run_cli


@dataclass
class Args:
    trajectories: int = 400
    """trajectories written (shuffled episode order, as two workers commit them)"""
    length: int = 100
    """frames per trajectory"""
    chunk_frames: int = 1024
    """frames per chunk (collect_demos' default)"""
    dir: Path | None = None
    """folder on the disk to measure (None: a temporary folder)"""
    json: bool = False
    """print one JSON object"""


def allocated_bytes(path: Path) -> int:
    """Bytes of disk blocks under `path` (sparse files count what is written, not their length); files the
    merge deletes while this walks are skipped."""
    total = 0
    for folder, _, files in os.walk(path):  # os.walk ignores folders that vanish
        for name in files:
            try:
                total += os.stat(os.path.join(folder, name)).st_blocks * 512
            except FileNotFoundError:
                pass
    return total


def main(args: Args) -> None:
    import torch
    from tensordict import TensorDict

    from cnav_sapien.demos.store import StageStore

    base = Path(tempfile.mkdtemp(prefix="bench_merge_", dir=args.dir))
    try:
        root = base / "stage_1"
        store = StageStore.open(root, {"bench": True}, {"version": 0}, episodes=args.trajectories)
        g = torch.Generator().manual_seed(0)
        for n, episode in enumerate(torch.randperm(args.trajectories, generator=g).tolist()):
            t = args.length
            store.add(TensorDict({
                "rgb": torch.full((t, 128, 128, 3), episode % 251, dtype=torch.uint8),
                "depth": torch.rand(t, 128, 128, 1, generator=g),
                "episode_index": torch.full((t,), episode), "traj_id": torch.full((t,), n), "t": torch.arange(t),
                "action": torch.zeros(t, dtype=torch.long)}, [t]), {"episode_index": episode, "success": True})
            if store.buffered_frames >= args.chunk_frames:
                store.flush()
        store.flush()
        chunks = allocated_bytes(root)
        largest = max(allocated_bytes(root / "chunks" / c["name"]) for c in store.manifest["chunks"])
        n_chunks = len(store.manifest["chunks"])
        peak, done = [chunks], threading.Event()

        def poll() -> None:
            while not done.is_set():
                peak.append(allocated_bytes(root))
                time.sleep(0.1)

        poller = threading.Thread(target=poll)
        poller.start()
        t0 = time.perf_counter()
        store.finalize()
        seconds = time.perf_counter() - t0
        done.set()
        poller.join()
        result = dict(trajectories=args.trajectories, frames=args.trajectories * args.length,
                      chunks=n_chunks,
                      chunks_gib=round(chunks / 2**30, 3), largest_chunk_gib=round(largest / 2**30, 3),
                      peak_gib=round(max(peak) / 2**30, 3), merged_gib=round(allocated_bytes(root) / 2**30, 3),
                      merge_s=round(seconds, 1), frames_per_s=round(args.trajectories * args.length / seconds),
                      within_target=max(peak) <= chunks + largest * 1.05)
    finally:
        shutil.rmtree(base, ignore_errors=True)
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(f"merge of {result['frames']} frames: {result['merge_s']} s ({result['frames_per_s']} frames/s); "
              f"chunks {result['chunks_gib']} GiB, peak {result['peak_gib']} GiB (target <= chunks + the largest "
              f"chunk, {result['largest_chunk_gib']} GiB: {'met' if result['within_target'] else 'missed'})")


if __name__ == "__main__":
    run_cli(main, tyro.cli(Args))

"""A grid of continual runs (archs x methods x seeds) and the paper-style table over them.

Runs are independent, so with `workers > 1` they go to separate processes (spawned; each renders and trains
with one thread); each run resumes on its own, so re-running the grid only does what is missing.
"""

from __future__ import annotations

import multiprocessing as mp
import os
from dataclasses import replace
from pathlib import Path

from .runner import RunConfig, prepare_run_dir, run_stages, validate


def _run_one(cfg: RunConfig) -> str:
    os.environ.setdefault("LP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    run_stages(cfg, progress=False)
    return str(Path(cfg.out) / cfg.name())


def parse_method(entry: str) -> tuple[str, tuple[str, ...]]:
    """A grid entry: "cnav" or "cnav:no_kd,uniform" (method, then its ablations after a colon)."""
    method, _, ablations = entry.partition(":")
    return method.strip(), tuple(a.strip() for a in ablations.split(",") if a.strip())


def run_benchmark(archs: list[str], methods: list[str], *, split: str = "hm3d", preset: str = "small",
                  seeds: list[int] | None = None, workers: int = 1, out: str = "runs",
                  base: RunConfig | None = None) -> Path:
    """Runs every (arch, method, seed) and writes `<out>/benchmark__<split>__<preset>/` (benchmark.md/.csv,
    comparison.md, sr_spl.png). A method entry may carry cnav ablations (`"cnav:no_kd"`, see `parse_method`);
    `base` supplies everything else (epochs, eval episodes, backbones ...). Invalid pairs (rnn + lora) are
    skipped with a note."""
    from .report import write_comparison_report
    from .strategies import StrategyError

    if workers < 1:
        raise ValueError(f"workers must be >= 1 (got {workers})")
    base = base or RunConfig()
    configs = []
    for arch in archs:
        for entry in methods:
            method, ablations = parse_method(entry)
            for seed in seeds or [0]:
                cfg = replace(base, arch=arch, method=method, split=split, preset=preset, seed=seed, out=out,
                              ablations=ablations)
                try:
                    validate(cfg)
                except StrategyError as e:
                    if (arch, method) != ("rnn", "lora"):  # a bad entry is an error, not a silent skip
                        raise
                    print(f"skip {arch} + {entry}: {e}")
                    continue
                configs.append(cfg)
    for cfg in configs:  # every entry is valid: now refuse a folder of another configuration before anything runs
        prepare_run_dir(cfg, create=False)
    if workers == 1:
        run_dirs = [_run_one(c) for c in configs]
    else:
        for c in configs[:1]:  # demonstrations and features are shared: build them once, first
            _run_one(c)
        with mp.get_context("spawn").Pool(workers) as pool:
            run_dirs = pool.map(_run_one, configs)
    out_dir = Path(out) / f"benchmark__{split}__{preset}"
    write_comparison_report([Path(d) for d in run_dirs], out_dir)
    return out_dir

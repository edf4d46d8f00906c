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


def _share_first_stages(configs: list[RunConfig]) -> list[list[RunConfig]]:
    """Two waves: the first config of each (arch, seed) trains everything; the others adopt its stage 1."""
    sources: dict[tuple[str, int], RunConfig] = {}
    adopters = []
    for cfg in configs:
        key = (cfg.arch, cfg.seed)
        if key not in sources:
            sources[key] = cfg
        else:
            adopters.append(replace(cfg, first_stage_from=str(Path(cfg.out) / sources[key].name())))
    return [list(sources.values()), adopters]


def run_benchmark(archs: list[str], methods: list[str], *, split: str = "hm3d", preset: str = "small",
                  seeds: list[int] | None = None, workers: int = 1, out: str = "runs",
                  base: RunConfig | None = None, share_first_stage: bool = False) -> Path:
    """Runs every (arch, method, seed) and writes `<out>/benchmark__<split>__<preset>/` (benchmark.md/.csv,
    comparison.md, sr_spl.png). A method entry may carry cnav ablations (`"cnav:no_kd"`, see `parse_method`);
    `base` supplies everything else (epochs, eval episodes, backbones ...). Invalid pairs (rnn + lora) are
    skipped with a note. `share_first_stage`: stage 1 is plain BC for every method, so per (arch, seed) only the
    first entry trains it and the others adopt it (`RunConfig.first_stage_from`); those sources run first."""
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
    waves = _share_first_stages(configs) if share_first_stage else [configs[:1], configs[1:]]
    for wave in waves:  # the first wave builds what later ones share (demos, features, first stages)
        if workers == 1 or len(wave) < 2:
            for cfg in wave:
                _run_one(cfg)
        else:
            with mp.get_context("spawn").Pool(workers) as pool:
                pool.map(_run_one, wave)
    run_dirs = [str(Path(c.out) / c.name()) for c in configs]  # table rows in the grid's order
    out_dir = Path(out) / f"benchmark__{split}__{preset}"
    write_comparison_report([Path(d) for d in run_dirs], out_dir)
    return out_dir

"""A grid of continual runs (archs x methods x seeds) and the paper-style table over them.

Runs are independent, and there are three ways to run them. One after the other (`workers=1`). In spawned
processes (`workers > 1`; each renders and trains with one thread), in two waves: the first run (with
`share_first_stage`, the first method of each arch and seed) builds what the others share. Or as Ray tasks
(`ray=True`; the optional extra `cnav-sapien[ray]`): a local Ray started on this machine, or the running
cluster at `ray_address`. Each task is one run and asks for its CPU share (`cpus_per_run`); all are submitted
at once, and demonstration collection and feature encoding stay shared through their folder locks
(`cnav_sapien.fileio.directory_lock`: the first run that needs them builds them, the others wait, then load);
with `share_first_stage` a run that adopts stage 1 waits for the task of its source. On Ray, finished runs
(results.json and every stage done) are skipped, and a failed run is reported with its error while the others
go on; after the table of the finished runs is written, `GridFailures` names the failed ones.

Seeds are training seeds (`RunConfig.seed`); the evaluation episodes are the preset's, the same for every
seed, so the table's intervals pair seeds and methods episode by episode (`continual.intervals`). Each run
resumes on its own, so re-running the grid only does what is missing.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import sys
from collections.abc import Mapping
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any

from .progress_commit import finished_stages, progress_for, restore_progress
from .runner import RunConfig, prepare_run_dir, run_stages, validate

RAY_ENV_PREFIXES = ("CNAV_",)
RAY_ENV_NAMES = ("LP_NUM_THREADS", "HF_HUB_OFFLINE")
"""environment variables the driver hands to its Ray tasks (data and cache folders, thread counts)"""


class GridError(ValueError):
    """A grid that cannot start (bad options, Ray asked for but not installed); one line."""


class GridFailures(RuntimeError):
    """Runs of a Ray grid failed; the others finished and their table is in `out_dir` (None if none finished).
    `failures` maps each failed run's name to its error."""

    def __init__(self, failures: Mapping[str, str], out_dir: Path | None) -> None:
        self.failures, self.out_dir = dict(failures), out_dir
        names = ", ".join(f"{name} ({error})" for name, error in self.failures.items())
        super().__init__(f"{len(self.failures)} run{'s' if len(self.failures) > 1 else ''} failed: {names}")


def _run_one(cfg: RunConfig, strategies: Mapping[str, str] | None = None) -> str:
    """One run in this process; `strategies` ({method: "module:Class"}, `worker_import_paths`) are the
    strategies registered at run time in the driver, which a spawned worker or a Ray task imports first."""
    from .strategies import import_strategies

    os.environ.setdefault("LP_NUM_THREADS", "1")
    import torch

    import_strategies(dict(strategies or {}))
    torch.set_num_threads(1)
    run_stages(cfg, progress=False)
    return str(Path(cfg.out) / cfg.name())


def _ray_task(cfg: RunConfig, strategies: Mapping[str, str], *after: str) -> str:
    """One run as a Ray task; `after` are the results of the tasks it waits for (its stage-1 source)."""
    return _run_one(cfg, strategies)


def parse_method(entry: str) -> tuple[str, tuple[str, ...]]:
    """A grid entry: "cnav" or "cnav:no_kd,uniform" (method, then its ablations after a colon), or an
    out-of-tree strategy "package.module:Class" (no ablations; told apart by the text before the colon not
    being a method name)."""
    from .strategies import available_methods

    method, _, ablations = entry.partition(":")
    if ablations and method.strip() not in available_methods():
        return entry.strip(), ()
    return method.strip(), tuple(a.strip() for a in ablations.split(",") if a.strip())


def _share_first_stages(configs: list[RunConfig], committed: Mapping[str, Path] | None = None
                        ) -> list[list[RunConfig]]:
    """Two waves: the first config of each (arch, seed) trains everything; the others adopt its stage 1.
    A config in `committed` ({run name: committed folder}, `committed_runs`) is in neither wave, and a committed
    source's folder is the others' stage-1 source (with a `first_stage_policy`, which holds the weights the
    commit left out)."""
    committed = committed or {}
    sources: dict[tuple[str, int], RunConfig] = {}
    adopters = []
    for cfg in configs:
        key = (cfg.arch, cfg.seed)
        if key not in sources:
            sources[key] = cfg
        else:
            source = sources[key].name()
            folder = committed.get(source, Path(cfg.out) / source)
            adopters.append(replace(cfg, first_stage_from=str(folder)))
    return [[c for c in wave if c.name() not in committed] for wave in (list(sources.values()), adopters)]


def committed_runs(configs: list[RunConfig], folder: str | Path) -> dict[str, Path]:
    """{run name: its folder} of the configs already committed in `folder` (`scripts/commit_run.py`: a
    results.json under the run's name), so that a grid resumed on another machine, whose runs/ is gone, skips
    them. A committed run of another configuration under the same name raises `RunError` (one line)."""
    found = {}
    for cfg in configs:
        run_dir = Path(folder) / cfg.name()
        if (run_dir / "results.json").is_file():
            prepare_run_dir(replace(cfg, out=str(folder)), create=False)  # refuses another configuration
            found[cfg.name()] = run_dir
    return found


def restore_committed_progress(configs: list[RunConfig], folder: str | Path) -> dict[str, int]:
    """Restore into `runs/` the progress commits (`continual.progress_commit`) in `folder` of the unfinished
    `configs`, so that a grid on another machine resumes each after its last committed stage; returns {run name:
    finished stages}. A progress folder of another configuration under a run's name raises `RunError`."""
    restored = {}
    for cfg in configs:
        saved = Path(folder) / cfg.name()
        if not (saved / "config.json").is_file():
            continue
        prepare_run_dir(replace(cfg, out=str(folder)), create=False)  # refuses another configuration
        before = finished_stages(Path(cfg.out) / cfg.name())
        restored[cfg.name()] = restore_progress(saved, Path(cfg.out) / cfg.name())
        if restored[cfg.name()] > before:
            print(f"resume {cfg.name()}: {restored[cfg.name()]} finished stages (progress committed in {folder})")
        else:
            print(f"resume {cfg.name()}: its folder in {cfg.out} has {before} finished stages, as many as or more "
                  f"than its progress commit in {folder}; kept")
    return restored


def run_finished(cfg: RunConfig) -> bool:
    """Whether the run folder holds a finished run: results.json and every stage's done.json."""
    return run_finished_folder(Path(cfg.out) / cfg.name(), len(cfg.stage_order))


def run_finished_folder(run_dir: str | Path, stages: int | None = None) -> bool:
    """Whether `run_dir` holds a finished run of `stages` stages (None: as many as its results.json lists)."""
    run_dir = Path(run_dir)
    if not (run_dir / "results.json").is_file():
        return False
    if stages is None:
        stages = len(json.loads((run_dir / "results.json").read_text()).get("stages") or [None])
    return all((run_dir / f"stage_{k}" / "done.json").is_file() for k in range(1, stages + 1))


def cpu_share(cfg: RunConfig) -> float:
    """CPUs one run keeps busy: its torch threads, evaluation workers or collection workers, whichever is most."""
    return float(max(cfg.torch_threads, cfg.eval_workers, cfg.collect_workers))


def import_ray() -> Any:
    """The `ray` module, or a one-line `GridError` saying how to install it."""
    try:
        import ray
    except ImportError:
        raise GridError("--ray needs the optional dependency ray: pip install 'cnav-sapien[ray]'") from None
    return ray


def _error_text(error: BaseException) -> str:
    cause = getattr(error, "cause", None) or error  # a RayTaskError wraps the run's own exception
    lines = str(cause).strip().splitlines()
    return f"{type(cause).__name__}: {lines[-1] if lines else ''}".rstrip(": ")


def gather(ray: Any, tasks: Mapping[Any, str], *, after: Mapping[str, str] | None = None
           ) -> tuple[list[str], dict[str, str]]:
    """Wait for Ray tasks {object ref: run name} as they finish: (finished names, {failed name: error}). A
    failure is printed when it happens and the others go on; `after` ({run: the run it waited for}) tells a
    run that failed because its source did."""
    pending, done, failures = list(tasks), [], {}
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        for ref in ready:
            name = tasks[ref]
            try:
                ray.get(ref)
            except Exception as e:  # any failure of one run is reported, not raised
                source = (after or {}).get(name)
                failures[name] = (f"its stage-1 source {source} failed" if source in failures
                                  else _error_text(e))
                print(f"run {name} failed: {failures[name]}", file=sys.stderr, flush=True)
            else:
                done.append(name)
                print(f"run {name} finished ({len(done) + len(failures)}/{len(tasks)})", flush=True)
    return done, failures


def _ray_env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if k.startswith(RAY_ENV_PREFIXES) or k in RAY_ENV_NAMES}


def run_on_ray(configs: list[RunConfig], *, address: str | None = None, num_cpus: int | None = None,
               cpus_per_run: float | None = None) -> dict[str, str]:
    """Run `configs` as Ray tasks (skipping finished ones); returns {failed run: error}. Joins the cluster at
    `address`, else uses an already started Ray, else starts a local one with `num_cpus` (default: all) and
    stops it at the end. A config whose `first_stage_from` is another config's folder waits for that task (a
    folder outside the grid, e.g. a committed run, is there already).
    A strategy registered at run time must be importable on every node (`worker_import_paths`)."""
    from .strategies import worker_import_paths

    strategies = worker_import_paths(cfg.method for cfg in configs)
    ray = import_ray()
    started = not ray.is_initialized()
    if started:
        where = {"address": address} if address else {"num_cpus": num_cpus or os.cpu_count()}
        ray.init(**where, include_dashboard=False, runtime_env={"env_vars": _ray_env()})
    try:
        task = ray.remote(_ray_task)
        refs: dict[str, Any] = {}
        after: dict[str, str] = {}
        folders = {Path(c.out) / c.name(): c.name() for c in configs}
        for cfg in configs:
            name = cfg.name()
            if run_finished(cfg):
                print(f"skip {name}: finished")
                continue
            # the source's task, when the folder is one of this grid's (not, e.g., a committed run elsewhere)
            source = folders.get(Path(cfg.first_stage_from)) if cfg.first_stage_from else None
            waits = [refs[source]] if source in refs else []
            if waits:
                after[name] = source
            refs[name] = task.options(num_cpus=cpus_per_run or cpu_share(cfg), max_retries=0,
                                      name=name).remote(cfg, strategies, *waits)
        _, failures = gather(ray, {ref: name for name, ref in refs.items()}, after=after)
    finally:
        if started:
            ray.shutdown()
    return failures


RUN_MINUTES = {"tiny": 10.0, "small": 120.0}
"""rough wall minutes of one four-stage run on a 2-core CPU machine (README, "Run the benchmark": small's
collection + 1 h 40 min of training and evaluation; tiny takes minutes); paper: no estimate (GPU scale)"""


def estimate_minutes(configs: list[RunConfig], workers: int = 1) -> float | None:
    """Rough wall minutes of the unfinished runs in `configs` with `workers` in parallel (`RUN_MINUTES`);
    None when a run's preset has no estimate."""
    todo = [c for c in configs if not run_finished(c)]
    if any(c.preset not in RUN_MINUTES for c in todo):
        return None
    return sum(RUN_MINUTES[c.preset] for c in todo) / max(1, min(workers, len(todo) or 1))


def format_minutes(minutes: float | None) -> str:
    if minutes is None:
        return "unknown (no estimate for this preset)"
    return f"about {minutes:.0f} min" if minutes < 120 else f"about {minutes / 60:.0f} h"


def fill_run_template(template: str, *, arch: str, seed: int, option: str = "first_stage_policy") -> str:
    """One run's path from a grid's path template: `template` with `{arch}` and `{seed}` filled (a grid of
    several seeds needs one stage-1 checkpoint per seed, e.g. `.../bev_..._s{seed}_eval/policy.pt`, and one
    stage-1 source folder per seed); one line naming `option` for any other placeholder."""
    try:
        return template.format(arch=arch, seed=seed)
    except (KeyError, IndexError, ValueError) as e:
        raise GridError(f"{option} {template!r}: only {{arch}} and {{seed}} can be filled in ({e})") from None


def grid_configs(archs: list[str], methods: list[str], *, split: str = "hm3d", preset: str = "small",
                 seeds: list[int] | None = None, out: str = "runs", base: RunConfig | None = None,
                 first_stage_policy: str | None = None, first_stage_from: str | None = None) -> list[RunConfig]:
    """The validated `RunConfig` of every (arch, method, seed) of a grid, in that order; `base` supplies the
    rest. rnn + lora is skipped with a note (the paper reports none), any other bad entry raises.
    `first_stage_policy`: a checkpoint template (`fill_run_template`) that stands in for stage 1 of every
    run (`RunConfig.first_stage_policy`); `first_stage_from`: a template of the run folder each run adopts
    stage 1 from (`RunConfig.first_stage_from`)."""
    from .strategies import StrategyError

    base = base or RunConfig()
    configs = []
    for arch in archs:
        for entry in methods:
            method, ablations = parse_method(entry)
            for seed in seeds or [0]:
                start = fill_run_template(first_stage_policy, arch=arch, seed=seed) if first_stage_policy \
                    else base.first_stage_policy
                source = fill_run_template(first_stage_from, arch=arch, seed=seed, option="first_stage_from") \
                    if first_stage_from else base.first_stage_from
                cfg = replace(base, arch=arch, method=method, split=split, preset=preset, seed=seed, out=out,
                              ablations=ablations, first_stage_policy=start, first_stage_from=source)
                try:
                    validate(cfg)
                except StrategyError as e:
                    if (arch, method) != ("rnn", "lora"):  # a bad entry is an error, not a silent skip
                        raise
                    print(f"skip {arch} + {entry}: {e}")
                    continue
                configs.append(cfg)
    return configs


def run_benchmark(archs: list[str], methods: list[str], *, split: str = "hm3d", preset: str = "small",
                  seeds: list[int] | None = None, workers: int = 1, out: str = "runs",
                  base: RunConfig | None = None, share_first_stage: bool = False, ray: bool = False,
                  ray_address: str | None = None, ray_cpus: int | None = None,
                  cpus_per_run: float | None = None, max_minutes: float | None = None,
                  first_stage_policy: str | None = None, first_stage_from: str | None = None,
                  committed: str | Path | None = None) -> Path:
    """Runs every (arch, method, seed) and writes `<out>/benchmark__<split>__<preset>/` (benchmark.md/.csv,
    comparison.md, sr_spl.png). A method entry is a registered name (`continual.strategies.register_strategy`,
    or an installed entry point) or "package.module:Class", and may carry cnav ablations (`"cnav:no_kd"`, see
    `parse_method`); worker processes and Ray tasks import the strategies registered here at run time;
    `base` supplies everything else (epochs, eval episodes, backbones ...). Invalid pairs (rnn + lora) are
    skipped with a note. `share_first_stage`: stage 1 is plain BC for every method, so per (arch, seed) only the
    first entry trains it and the others adopt it (`RunConfig.first_stage_from`); those sources run first.
    `first_stage_policy`: every run starts from a given stage-1 checkpoint (`{arch}` / `{seed}` filled in, see
    `fill_run_template`); with `share_first_stage` only the first entry per (arch, seed) evaluates it.
    `first_stage_from`: every run adopts stage 1 from this run folder (a template like `first_stage_policy`'s;
    with `first_stage_policy`, a committed run folder of another method serves), so no run evaluates stage 1;
    not together with `share_first_stage`.
    `ray` (or a `ray_address`): the runs are Ray tasks (`run_on_ray`; `ray_cpus` CPUs for a local Ray,
    `cpus_per_run` per task); failed runs raise `GridFailures` after the table of the others is written.
    `max_minutes`: refuse (`GridError`, before anything runs) a grid whose `estimate_minutes` is longer or
    unknown (None: no limit).
    `committed`: a folder of committed runs (`benchmarks/hm3d-small`, `committed_runs`); the grid's runs found
    there are skipped and tabulated from there (with `share_first_stage`, a committed source serves its arch and
    seed's other methods), so one grid command resumes from what is committed; the unfinished runs' progress
    commits beside it (`<committed>/../in-progress/<name>`, `continual.progress_commit`) are restored into `out`
    first, so those runs continue after their last committed stage."""
    from .report import write_comparison_report
    from .strategies import worker_import_paths

    use_ray = ray or ray_address is not None
    if workers < 1:
        raise GridError(f"workers must be >= 1 (got {workers})")
    if use_ray and workers > 1:
        raise GridError("give --workers or --ray, not both (Ray schedules the runs on its CPUs)")
    if share_first_stage and first_stage_from:
        raise GridError("give --share-first-stage or --first-stage-from, not both (the folder gives every run its "
                        "stage 1)")
    if use_ray:
        import_ray()  # the one-line error before any work
    configs = grid_configs(archs, methods, split=split, preset=preset, seeds=seeds, out=out, base=base,
                           first_stage_policy=first_stage_policy, first_stage_from=first_stage_from)
    for cfg in configs:  # every entry is valid: now refuse a folder of another configuration before anything runs
        prepare_run_dir(cfg, create=False)
    done = committed_runs(configs, committed) if committed is not None else {}
    for name, folder in done.items():
        print(f"skip {name}: committed in {folder.parent}")
    to_run = [c for c in configs if c.name() not in done]
    if max_minutes is not None:
        minutes = estimate_minutes(to_run, 1 if use_ray else workers)
        todo = sum(not run_finished(c) for c in to_run)
        print(f"grid: {len(configs)} runs ({todo} to do), estimated {format_minutes(minutes)} on a 2-core machine")
        if minutes is None or minutes > max_minutes:
            raise GridError(f"the grid's {todo} runs to do take {format_minutes(minutes)} (over {max_minutes:.0f} "
                            "min); pass --yes to run it, or name fewer --archs / --methods / --seeds")
    if committed is not None:  # after the refusals above: nothing is written before them
        restore_committed_progress(to_run, progress_for(committed))
    waves = _share_first_stages(configs, done) if share_first_stage else [to_run[:1], to_run[1:]]
    failures: dict[str, str] = {}
    if use_ray:
        failures = run_on_ray([cfg for wave in waves for cfg in wave], address=ray_address, num_cpus=ray_cpus,
                              cpus_per_run=cpus_per_run)
    else:
        strategies = worker_import_paths(cfg.method for cfg in configs) if workers > 1 else {}
        for wave in waves:  # the first wave builds what later ones share (demos, features, first stages)
            if workers == 1 or len(wave) < 2:
                for cfg in wave:
                    _run_one(cfg)
            else:
                with mp.get_context("spawn").Pool(workers) as pool:
                    pool.map(partial(_run_one, strategies=strategies), wave)
    run_dirs = [done.get(c.name(), Path(c.out) / c.name()) for c in configs
                if c.name() not in failures]  # rows in the grid's order
    out_dir = Path(out) / f"benchmark__{split}__{preset}"
    if run_dirs:
        write_comparison_report(run_dirs, out_dir)
    if failures:
        raise GridFailures(failures, out_dir if run_dirs else None)
    return out_dir

"""Carry an unfinished continual run to another machine: its finished stages, committed as progress.

Why: `data/` and `runs/` vanish when the machine changes, and a session is stopped wherever it is. A `small`
run takes 70-95 min after ~50 min of demonstrations and encoding on a fresh machine, so the run a session
starts second never finishes there, and without this its finished stages (25-30 min each) are lost with the
machine (twice in this project's grid). A progress commit keeps what `continual.runner.run_stages` needs to
resume after the last finished stage, and the grid (`run_benchmark.py --committed benchmarks/<split>-<preset>`)
restores it into `runs/` on the next machine, which then collects again only the demonstrations its method
reads (the unfinished stages', and the finished ones' for replay and joint: `Strategy.needs_finished_stage_data`).

A progress folder, `<root>/in-progress/<split>-<preset>/<run>/`, holds:

- `config.json` (the run's identity: a restored folder of another configuration is refused as any resume is)
  and `command.txt`;
- `stage_<k>/{done.json, result.json, evaluation.json}` of every finished stage (the records the finished
  run's commit will need);
- the last finished stage's `policy.pt` and `strategy/` (its weights and the strategy's state: C-Nav's
  feature buffer, the generators), the only checkpoint a resume reads (`continual.runner.load_finished_stage`),
  and stage 1's when the run trained it (the grid's other methods of its seed adopt that one).

Checkpoints are large for git (a `small` bev policy is 15 MB, C-Nav's buffer 16 MB), so a file over
`MAX_PROGRESS_FILE_BYTES` is refused with its size (Data Replay's state names its stored trajectories instead
of holding them, `continual.strategies.replay`, so it is small too). Committing a
finished run (`continual.benchmark_commit.commit_run`) removes its progress folder.

Examples:
    >>> from continual.progress_commit import commit_progress, restore_progress
    >>> commit_progress("runs/bev__lwf__hm3d__small__0__s1policy", "benchmarks", command="python ...")  # doctest: +SKIP
    PosixPath('benchmarks/in-progress/hm3d-small/bev__lwf__hm3d__small__0__s1policy')
    >>> restore_progress("benchmarks/in-progress/hm3d-small/bev__lwf__hm3d__small__0__s1policy",
    ...                  "runs/bev__lwf__hm3d__small__0__s1policy")  # doctest: +SKIP
    3
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from cnav_sapien.fileio import copy_files_replacing, first_file_over

IN_PROGRESS = "in-progress"
CONFIG_FILE = "config.json"
COMMAND_FILE = "command.txt"
STAGE_RECORDS = ("done.json", "result.json", "evaluation.json")
CHECKPOINT = ("policy.pt", "strategy")
MAX_PROGRESS_FILE_BYTES = 48 * 1024 * 1024
"""the largest file a progress commit may hold (a checkpoint; git keeps every version of it)"""


class ProgressError(ValueError):
    """A run whose progress cannot be committed or restored; one line."""


def progress_root(root: str | Path, split: str, preset: str) -> Path:
    """`<root>/in-progress/<split>-<preset>`: the progress folders beside the committed runs of one table."""
    return Path(root) / IN_PROGRESS / f"{split}-{preset}"


def progress_for(committed: str | Path) -> Path:
    """The progress folder that goes with a committed-runs folder (`benchmarks/hm3d-small` ->
    `benchmarks/in-progress/hm3d-small`)."""
    committed = Path(committed)
    return committed.parent / IN_PROGRESS / committed.name


def finished_stages(run_dir: str | Path) -> int:
    """How many stages of `run_dir`, from the first, are finished (`stage_<k>/done.json`)."""
    k = 0
    while (Path(run_dir) / f"stage_{k + 1}" / "done.json").is_file():
        k += 1
    return k


def read_stage_done(stage_dir: str | Path) -> dict | None:
    """The finished stage's `done.json` (what a resume trusts), None while the stage is not finished. The one
    reader of that record: the runner's resume, its stage-1 provenance and the progress commit all use it."""
    path = Path(stage_dir) / "done.json"
    return json.loads(path.read_text()) if path.exists() else None


def _run_identity(run_dir: Path) -> dict:
    config = json.loads((run_dir / CONFIG_FILE).read_text())
    return {"split": config["identity"]["split"], "preset": config["identity"]["preset"],
            "stages": len(config["identity"]["stage_order"])}


def _stage_1_trained(run_dir: Path) -> bool:
    """Whether stage 1 was trained in this run (not a given checkpoint, not adopted from another run): then its
    checkpoint is what other methods of the grid adopt (`continual.runner.adopt_first_stage`)."""
    done = read_stage_done(run_dir / "stage_1") or {}
    return not ({"first_stage_policy", "adopted_from"} & done.keys())


def _progress_files(run_dir: Path, stages: int) -> list[Path]:
    """The files a progress commit copies from `run_dir` with `stages` finished, relative to it: every finished
    stage's records, the last one's checkpoint, and stage 1's when it was trained here (the grid's other
    methods adopt it)."""
    files = [Path(CONFIG_FILE)]
    for k in range(1, stages + 1):
        files += [Path(f"stage_{k}") / name for name in STAGE_RECORDS if (run_dir / f"stage_{k}" / name).is_file()]
    checkpoints = sorted({stages, *([1] if _stage_1_trained(run_dir) else [])})
    for k in checkpoints:
        for name in CHECKPOINT:
            path = run_dir / f"stage_{k}" / name
            if not path.exists():
                raise ProgressError(f"{path.parent} is finished but has no {name}: nothing to resume from")
            files += [p.relative_to(run_dir) for p in ([path] if path.is_file() else sorted(path.rglob("*")))
                      if p.is_file()]
    if (too_large := first_file_over(run_dir, files, MAX_PROGRESS_FILE_BYTES)) is not None:
        raise ProgressError(f"{too_large[0]} has {too_large[1] / 2**20:,.0f} MB, more than a progress commit may "
                            f"hold ({MAX_PROGRESS_FILE_BYTES / 2**20:.0f} MB): this run has to finish on one machine")
    return files


def commit_progress(run_dir: str | Path, root: str | Path = "benchmarks", *, command: str,
                    force: bool = False) -> Path:
    """Copy the finished stages of the unfinished run `run_dir` to `<root>/in-progress/<split>-<preset>/<run>/`
    (replacing an earlier progress commit of it, only once the new copy is complete); returns that folder.
    Refused (one line): no config.json, no finished stage, all stages finished (commit it with
    `scripts/commit_run.py` instead), or, without `force`, a progress commit there of another configuration
    or with more finished stages (work this copy would throw away)."""
    run_dir = Path(run_dir)
    if not command.strip():
        raise ProgressError("give the command that runs the run (it is committed with its progress)")
    if not (run_dir / CONFIG_FILE).is_file():
        raise ProgressError(f"{run_dir} is not a run folder: no {CONFIG_FILE}")
    run = _run_identity(run_dir)
    stages = finished_stages(run_dir)
    if stages == 0:
        raise ProgressError(f"{run_dir} has no finished stage: no progress to commit")
    if stages >= run["stages"]:
        raise ProgressError(f"{run_dir} has finished all {stages} stages: resume it once more (it writes its "
                            "results.json), then commit it as a finished run (scripts/commit_run.py)")
    files = _progress_files(run_dir, stages)
    dest = progress_root(root, run["split"], run["preset"]) / run_dir.name
    if (dest / CONFIG_FILE).is_file() and not force:
        if not _same_configuration(dest, run_dir):
            raise ProgressError(f"{dest} holds the progress of another configuration; give --force to replace it")
        if finished_stages(dest) > stages:
            raise ProgressError(f"{dest} holds {finished_stages(dest)} finished stages, {run_dir} only {stages}; "
                                "give --force to replace it")
    return copy_files_replacing(run_dir, files, dest, {COMMAND_FILE: command.strip() + "\n"})


def restore_progress(saved: str | Path, run_dir: str | Path) -> int:
    """Put the progress folder `saved` into the run folder `run_dir` when it holds more finished stages than
    `run_dir` does; returns the finished stages `run_dir` has afterwards. A run folder of this machine with as
    many finished stages or more is left as it is (its own work is never replaced); one with fewer gets the
    saved stages instead of its own (its unfinished stage is redone by the runner, as after any interruption).
    Refused (one line) when `run_dir`'s config.json is not the saved one's: another configuration."""
    saved, run_dir = Path(saved), Path(run_dir)
    have, kept = finished_stages(run_dir), finished_stages(saved)
    if (run_dir / CONFIG_FILE).is_file() and not _same_configuration(saved, run_dir):
        raise ProgressError(f"{run_dir} belongs to another configuration than its progress commit {saved}; "
                            "move one of them away")
    if have >= kept:
        return have
    run_dir.mkdir(parents=True, exist_ok=True)
    shutil.copy2(saved / CONFIG_FILE, run_dir / CONFIG_FILE)
    for k in range(1, kept + 1):
        stage = saved / f"stage_{k}"
        copy_files_replacing(stage, sorted(p.relative_to(stage) for p in stage.rglob("*") if p.is_file()),
                             run_dir / f"stage_{k}")
    return kept


def _same_configuration(a: Path, b: Path) -> bool:
    """Whether the run folders `a` and `b` have the same identity and backbones (their config.json)."""
    mine, theirs = (json.loads((d / CONFIG_FILE).read_text()) for d in (a, b))
    return mine.get("identity") == theirs.get("identity") and mine.get("backbones_id") == theirs.get("backbones_id")


def drop_progress(root: str | Path, split: str, preset: str, name: str) -> Path | None:
    """Remove the progress folder of the run `name` (its finished run is committed now); returns it if it
    existed."""
    folder = progress_root(root, split, preset) / name
    if not folder.exists():
        return None
    shutil.rmtree(folder)
    return folder

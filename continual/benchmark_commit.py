"""Commit a finished continual run to the benchmark: its small records under `benchmarks/<split>-<preset>/<run>/`.

Why: README's continual tables and claims are generated from committed files (`scripts/benchmark_table.py
--runs benchmarks/hm3d-small --write-readme`), so every number there is backed by a file in git, and a grid
spread over sessions resumes from what is committed. A committed run keeps what the tables and intervals read
and what says how it was made; checkpoints, strategy buffers and features stay in `runs/`:

- `results.json` (with per-episode outcomes, validated by `continual.results.load_results`), `config.json`;
- `stage_<k>/evaluation.json` (per-episode records: steps, distances, stop probability) and `stage_<k>/done.json`
  (which stage, and where an adopted stage 1 came from);
- `command.txt`: the command that made the run.

A run is finished when results.json and every stage's done.json exist. Committing the same run again changes
nothing; a different run under the same name is refused unless `force`. The folder is written beside its
destination, then renamed into place, so an interrupted commit leaves no half-copied run. The benchmark
folder's `README.md` (`index_markdown`) lists every committed run with its command and is rewritten on each
commit.

Examples:
    >>> from continual.benchmark_commit import commit_run
    >>> commit_run("runs/bev__finetune__hm3d__small__0", "benchmarks",
    ...            command="python scripts/run_stages.py --arch bev --method finetune --preset small")  # doctest: +SKIP
    PosixPath('benchmarks/hm3d-small/bev__finetune__hm3d__small__0')
"""

from __future__ import annotations

import filecmp
from collections.abc import Sequence
from pathlib import Path

from cnav_sapien.fileio import atomic_write_text, copy_files_replacing, first_file_over
from continual.claims import entry_name
from continual.progress_commit import drop_progress
from continual.results import RESULTS_FILE, ResultsError, RunResults, load_results
from continual.timing import TIMING_HEADER, timing_row

CONFIG_FILE = "config.json"
COMMAND_FILE = "command.txt"
INDEX_FILE = "README.md"
STAGE_FILES = ("evaluation.json", "done.json")
MAX_FILE_BYTES = 4 * 1024 * 1024
"""the largest file a committed run may hold: records, never checkpoints"""


class CommitError(ValueError):
    """A run that cannot be committed (unfinished, too large, or another run already under its name)."""


def benchmark_dir(root: str | Path, split: str, preset: str) -> Path:
    """`<root>/<split>-<preset>`: where the committed runs of one table live."""
    return Path(root) / f"{split}-{preset}"


def run_files(run_dir: str | Path) -> list[Path]:
    """The files of a finished run that get committed, relative to its folder (`CommitError` when unfinished)."""
    run_dir = Path(run_dir)
    for name in (RESULTS_FILE, CONFIG_FILE):
        if not (run_dir / name).is_file():
            raise CommitError(f"{run_dir} is not a finished run: no {name}")
    try:
        stages = len(load_results(run_dir).stages)
    except ResultsError as e:
        raise CommitError(f"{run_dir}: {e}") from None
    files = [Path(RESULTS_FILE), Path(CONFIG_FILE)]
    for k in range(1, stages + 1):
        if not (run_dir / f"stage_{k}" / "done.json").is_file():
            raise CommitError(f"{run_dir} is not a finished run: stage_{k}/done.json is missing")
        files += [Path(f"stage_{k}") / name for name in STAGE_FILES if (run_dir / f"stage_{k}" / name).is_file()]
    if (too_large := first_file_over(run_dir, files, MAX_FILE_BYTES)) is not None:
        raise CommitError(f"{too_large[0]} has {too_large[1]:,} bytes, more than a committed record may "
                          f"({MAX_FILE_BYTES:,})")
    return files


def _same_run(a: Path, b: Path) -> bool:
    return all((b / name).is_file() and filecmp.cmp(a / name, b / name, shallow=False)
               for name in (RESULTS_FILE, CONFIG_FILE))


def commit_run(run_dir: str | Path, root: str | Path = "benchmarks", *, command: str, force: bool = False) -> Path:
    """Copy the finished run `run_dir` to `<root>/<split>-<preset>/<run folder name>/` and rewrite that
    folder's README; returns the committed folder. `command` is the command that made the run (kept in
    command.txt and listed in the README). A folder there holding another run (other results.json or
    config.json) is replaced only with `force`. The run's progress commit (`continual.progress_commit`), if
    any, is removed."""
    run_dir = Path(run_dir)
    if not command.strip():
        raise CommitError("give the command that made the run (it is committed with it)")
    files = run_files(run_dir)
    run = load_results(run_dir)
    table = benchmark_dir(root, run.split, run.preset)
    dest = table / run_dir.name
    if dest.exists():
        if _same_run(run_dir, dest) and (dest / COMMAND_FILE).is_file() and \
                (dest / COMMAND_FILE).read_text().strip() == command.strip():
            write_index(table)
            drop_progress(root, run.split, run.preset, run_dir.name)
            return dest
        if not force and not _same_run(run_dir, dest):
            raise CommitError(f"{dest} holds another run (its results.json or config.json differ from "
                              f"{run_dir}'s); give --force to replace it")
    copy_files_replacing(run_dir, files, dest, {COMMAND_FILE: command.strip() + "\n"})
    write_index(table)
    drop_progress(root, run.split, run.preset, run_dir.name)  # its progress commit, if any, is superseded
    return dest


def _committed(table: Path) -> list[tuple[str, RunResults, str]]:
    return [(path.parent.name, load_results(path),
             (path.parent / COMMAND_FILE).read_text().strip() if (path.parent / COMMAND_FILE).is_file() else "")
            for path in sorted(table.glob(f"*/{RESULTS_FILE}"))]


def _episodes_per_category(run: RunResults) -> str:
    counts = sorted({r.episodes for s in run.stages for r in s.per_category.values()})
    return str(counts[0]) if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"


def index_markdown(table: str | Path, runs: Sequence[tuple[str, RunResults, str]] | None = None) -> str:
    """The README of a benchmark folder `<root>/<split>-<preset>`: what a committed run holds, how runs get
    there, one row per run (arch, method, seed, stages, eval episodes per category, its command), then where
    each run's time went (`continual.timing.timing_row`)."""
    table = Path(table)
    runs = _committed(table) if runs is None else runs
    split, _, preset = table.name.partition("-")
    root, where = table.parent.name or ".", f"{table.parent.name}/{table.name}"
    lines = [f"# Committed runs: {split} split, `{preset}` preset", "",
             "Finished continual runs, one folder each: `results.json` (with per-episode outcomes), `config.json`, "
             "`stage_<k>/evaluation.json` (per-episode records) and `stage_<k>/done.json`, and `command.txt`, the "
             "command that made the run; no checkpoints, buffers or features. A run gets here with",
             "", "```bash",
             f"python scripts/commit_run.py runs/<run> --to {root} --command \"<the command that "
             "made it>\"", "```", "",
             f"README's continual tables and the paper's claims are generated from this folder: `python "
             f"scripts/benchmark_table.py --runs {where} --write-readme` (`--json`: the same, "
             "machine-readable). This file is rewritten by each commit.", ""]
    if not runs:
        lines.append("No run is committed yet: the grid is unmeasured.")
    else:
        lines += ["| run | arch | method | seed | stages | eval episodes per category | command |",
                  "|---|---|---|---|---|---|---|"]
        for name, run, command in runs:
            shown = (command or "(not recorded)").replace("|", "\\|")
            lines.append(f"| `{name}` | {run.arch} | {entry_name(run.method, run.ablations)} | {run.seed} | "
                         f"{'-'.join(str(k) for k in run.stage_order)} | {_episodes_per_category(run)} | "
                         f"`{shown}` |")
        timed = [row for name, run, _ in runs if (row := timing_row(name, run)) is not None]
        if timed:
            lines += ["", "Where each run's time went (`continual.timing.run_breakdown` over its stages; README shows "
                      "the run of median wall time, and per method the median and range):", "", *TIMING_HEADER, *timed]
    return "\n".join(lines) + "\n"


def write_index(table: str | Path) -> Path:
    """Rewrite `<table>/README.md` (`index_markdown`) atomically; returns its path."""
    return atomic_write_text(Path(table) / INDEX_FILE, index_markdown(table))


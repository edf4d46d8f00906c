"""Human-readable reports of continual runs: `report.md` and PNG plots beside `results.json`.

One run (`write_report(run_dir)`): a header (arch, method, split, preset, seed, ablations, stage order), Avg /
Last, forgetting, memory, a per-stage table (SR, SPL, SR on new and old categories), the stage x category SR
matrix and hyper-parameters; every SR / SPL with its 95 % interval (`continual.intervals`). Three plots:
`sr_spl.png` (SR solid with its 95 % interval shaded, SPL dashed per stage, as the paper's benchmark
figure), `old_new.png` (old vs new category SR per stage with 95 % error bars, as the appendix tables) and
`sr_matrix.png` (heat map of the SR matrix).
Several runs (`write_comparison_report(run_dirs, out_dir)`): the benchmark table, old / new SR per stage and
method (means over seeds with intervals over episodes and seeds), one row per run and seed, and one
`sr_spl.png` panel per (split, arch) with one colour per method; seeds of one method are averaged.

Examples:
    >>> from continual.report import write_comparison_report, write_report
    >>> write_report("runs/rnn__cnav__hm3d__0__1700000000")  # doctest: +SKIP
    PosixPath('runs/rnn__cnav__hm3d__0__1700000000/report.md')
"""

from __future__ import annotations

import io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from agents.registry import ARCHS
from cnav_sapien.fileio import atomic_write_bytes, atomic_write_text
from continual.benchmark_table import (
    ARCH_LABELS,
    MISSING,
    benchmark_table,
    row_key,
    row_label,
    run_row,
    write_benchmark_table,
)
from continual.intervals import Bootstrap, MissingEpisodes, format_ci, stage_statistic
from continual.results import ResultsError, RunResults, load_results
from continual.timing import format_breakdown, run_breakdown

REPORT_FILE = "report.md"
COMPARISON_FILE = "comparison.md"
SR_SPL_PNG = "sr_spl.png"
OLD_NEW_PNG = "old_new.png"
SR_MATRIX_PNG = "sr_matrix.png"
DPI = 120


def format_bytes(n: int) -> str:
    """`n` bytes in binary units: "0 B", "512 B", "1.5 KiB", "3.2 MiB", "1.1 GiB"."""
    value = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if value < 1024 or unit == "TiB":
            return f"{int(value)} B" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1024
    raise AssertionError("unreachable")


def _pct(value: float | None, ci: Sequence[float] | None = None) -> str:
    return MISSING if value is None else format_ci(value, ci)


INTERVAL_NOTE = ("Brackets: 95 % intervals; Wilson over a category's episodes for one category after one stage, "
                 "a seeded bootstrap over episodes (and seeds) for everything aggregated (`continual.intervals`).")


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    rule = "|" + "|".join(":---:" if i else ":---" for i in range(len(header))) + "|"
    return ["| " + " | ".join(header) + " |", rule, *["| " + " | ".join(row) + " |" for row in rows]]


def _save_png(fig: Figure, path: Path) -> Path:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI, bbox_inches="tight")
    return atomic_write_bytes(path, buffer.getvalue())


# ---- curves ----------------------------------------------------------------------------------------------
class _Curve:
    """Stage-wise SR / SPL / SR new / SR old of one method in one (split, arch) panel, averaged over seeds;
    stages are positions in the learning sequence (1, 2, ...)."""

    def __init__(self, runs: Sequence[RunResults]) -> None:
        lengths = {len(r.stages) for r in runs}
        if len(lengths) != 1:
            raise ResultsError(f"runs of {runs[0].label} on {runs[0].split}/{runs[0].arch} have different stage "
                               f"counts {sorted(lengths)}; cannot average them")
        self.label = row_label(*run_row(runs[0]))
        self.runs = list(runs)
        self.seeds = len(runs)
        self.stages = list(range(1, len(runs[0].stages) + 1))
        self.sr = self._mean(runs, "sr")
        self.spl = self._mean(runs, "spl")
        self.sr_new = self._mean(runs, "sr_new")
        self.sr_old = self._mean(runs, "sr_old")

    @staticmethod
    def _mean(runs: Sequence[RunResults], key: str) -> list[float | None]:
        out = []
        for k in range(len(runs[0].stages)):
            values = [getattr(r.stages[k], key) for r in runs if getattr(r.stages[k], key) is not None]
            out.append(sum(values) / len(values) if values else None)
        return out


def _panels(runs: Sequence[RunResults]) -> dict[tuple[str, str], list[_Curve]]:
    """{(split, arch): curves in benchmark row order}, archs in ARCHS order."""
    grouped: dict[tuple[str, str], dict[tuple, list[RunResults]]] = {}
    for run in runs:
        grouped.setdefault((run.split, run.arch), {}).setdefault(row_key(*run_row(run)), []).append(run)
    order = sorted(grouped, key=lambda k: (k[0], ARCHS.index(k[1]) if k[1] in ARCHS else len(ARCHS), k[1]))
    return {key: [_Curve(grouped[key][row]) for row in sorted(grouped[key])] for key in order}


def method_colours(labels: Sequence[str]) -> dict[str, tuple]:
    """One colour per method label, in order (tab10, tab20 past ten): the same method keeps its colour across a
    comparison's panels."""
    palette = colormaps["tab10" if len(labels) <= 10 else "tab20"]
    return {label: palette(i % palette.N) for i, label in enumerate(labels)}


def _sr_band(curve: _Curve, bootstrap: Bootstrap) -> tuple[list[float], list[float]] | None:
    """Per stage the 95 % interval of the curve's SR (over episodes and seeds, as the tables), or None where
    one cannot be computed."""
    lows, highs = [], []
    for k in range(len(curve.stages)):
        estimate = bootstrap.estimate(curve.runs, stage_statistic(k, "sr"))
        if estimate.low is None:
            return None
        lows.append(estimate.low)
        highs.append(estimate.high)
    return lows, highs


def plot_sr_spl(runs: Sequence[RunResults], path: str | Path) -> Path:
    """SR (solid, its 95 % interval shaded) and SPL (dashed) per stage; one panel per (split, arch), one colour
    per method. Why the band: one episode moves a stage's SR by several points, so curves that cross inside
    each other's band are not told apart."""
    panels = _panels(runs)
    bootstrap = Bootstrap()
    labels = list(dict.fromkeys(c.label for curves in panels.values() for c in curves))
    colours = method_colours(labels)
    cols = min(len(panels), 4)
    rows = -(-len(panels) // cols)
    fig = Figure(figsize=(4.2 * cols, 3.4 * rows + 0.6))
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax, ((split, arch), curves) in zip(axes.flat, panels.items(), strict=False):
        for curve in curves:
            band = _sr_band(curve, bootstrap)
            if band is not None:
                ax.fill_between(curve.stages, *band, color=colours[curve.label], alpha=0.12, lw=0)
            ax.plot(curve.stages, curve.sr, "-o", color=colours[curve.label], markersize=4)
            ax.plot(curve.stages, curve.spl, "--s", color=colours[curve.label], markersize=3)
        stages = sorted({k for c in curves for k in c.stages})
        ax.set_xticks(stages, [f"Stage {k}" for k in stages])
        ax.set_title(f"{split.upper()}-{ARCH_LABELS.get(arch, arch)}")
        ax.set_ylabel("%")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(panels):]:
        ax.set_visible(False)
    handles = [Line2D([], [], color=colours[label], lw=2, label=label) for label in labels]
    handles += [Line2D([], [], color="black", ls="-", label="SR (band: 95 % interval)"),
                Line2D([], [], color="black", ls="--", label="SPL")]
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 9), frameon=False,
               bbox_to_anchor=(0.5, 0.0))
    fig.tight_layout(rect=(0, 0.1 if rows == 1 else 0.06, 1, 1))
    return _save_png(fig, Path(path))


def _error_bars(values: Sequence[float], intervals: Sequence[list[float] | None]) -> np.ndarray:
    """matplotlib's [2, n] yerr (distances below and above each value) from stored [low, high] intervals; zero
    where a value has none."""
    err = np.zeros((2, len(values)))
    for i, (v, ci) in enumerate(zip(values, intervals, strict=True)):
        if ci is not None and not np.isnan(v):
            err[:, i] = (max(0.0, v - ci[0]), max(0.0, ci[1] - v))
    return err


def plot_old_new(run: RunResults, path: str | Path) -> Path:
    """Bars of SR on old (previously seen) and new categories per stage, with their stored 95 % intervals as
    error bars; no old bar at stage 1."""
    stages = list(range(1, len(run.stages) + 1))
    x = np.arange(len(stages))
    width = 0.38
    fig = Figure(figsize=(1.4 * len(stages) + 2.5, 3.6))
    ax = fig.subplots()
    old = [np.nan if s.sr_old is None else s.sr_old for s in run.stages]
    new = [s.sr_new for s in run.stages]
    err_old = _error_bars(old, [s.sr_old_ci95 for s in run.stages])
    err_new = _error_bars(new, [s.sr_new_ci95 for s in run.stages])
    bars_old = ax.bar(x - width / 2, old, width, yerr=err_old, capsize=3, label="old categories", color="tab:blue")
    bars_new = ax.bar(x + width / 2, new, width, yerr=err_new, capsize=3, label="new categories",
                      color="tab:orange")
    for bars, values in ((bars_old, old), (bars_new, new)):
        ax.bar_label(bars, labels=["" if np.isnan(v) else f"{v:.1f}" for v in values], fontsize=8, padding=2)
    ax.set_xticks(x, [f"Stage {k}" for k in stages])
    ax.set_ylabel("SR (%)")
    ax.set_ylim(0, 105)
    ax.set_title(f"{row_label(*run_row(run))} ({run.arch}, {run.split}): old vs new SR")
    ax.legend(frameon=False, loc="upper right")
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return _save_png(fig, Path(path))


def plot_sr_matrix(run: RunResults, path: str | Path) -> Path:
    """Heat map of SR per stage (rows) and category (columns), values in the cells, unseen cells blank."""
    matrix = run.sr_matrix if run.sr_matrix is not None else run.finalize().sr_matrix
    values = np.array([[np.nan if v is None else v for v in row] for row in matrix.sr], dtype=float)
    cols, rows = len(matrix.categories), len(matrix.stages)
    fig = Figure(figsize=(max(4.0, 0.75 * cols + 2.0), 0.6 * rows + 2.0))
    ax = fig.subplots()
    cmap = colormaps["viridis"].with_extremes(bad="white")
    image = ax.imshow(np.ma.masked_invalid(values), cmap=cmap, vmin=0, vmax=100, aspect="auto")
    for i in range(rows):
        for j in range(cols):
            if not np.isnan(values[i, j]):
                ax.text(j, i, f"{values[i, j]:.0f}", ha="center", va="center", fontsize=8,
                        color="white" if values[i, j] < 55 else "black")
    ax.set_xticks(range(cols), [c.replace("_", " ") for c in matrix.categories], rotation=45, ha="right")
    ax.set_yticks(range(rows), [f"Stage {k}" for k in range(1, rows + 1)])
    ax.set_title("SR (%) per stage and category")
    fig.colorbar(image, ax=ax, label="SR (%)", fraction=0.03, pad=0.02)
    fig.tight_layout()
    return _save_png(fig, Path(path))


# ---- markdown --------------------------------------------------------------------------------------------
def _header(run: RunResults) -> list[str]:
    order = " → ".join(str(k) for k in run.stage_order)
    fields = [("arch", run.arch), ("method", run.method), ("ablations", ", ".join(run.ablations) or "none"),
              ("split", run.split), ("preset", run.preset), ("seed", str(run.seed)), ("stage order", order)]
    return [f"# {row_label(*run_row(run))} · {run.arch} · {run.split} ({run.preset} preset, "
            f"seed {run.seed})", "", *_table(["field", "value"], [[k, f"`{v}`"] for k, v in fields])]


def _stage_rows(run: RunResults) -> tuple[list[str], list[list[str]]]:
    soft = any(s.soft_spl is not None for s in run.stages)
    header = ["Stage", "Split stage", "New categories", "Seen", "SR", "SPL", *(["Soft SPL"] if soft else []),
              "SR new", "SR old", "Train time"]
    rows = []
    for k, s in enumerate(run.stages, start=1):
        rows.append([str(k), str(s.stage), ", ".join(s.new_categories), str(len(s.categories)),
                     _pct(s.sr, s.sr_ci95), _pct(s.spl, s.spl_ci95), *([_pct(s.soft_spl)] if soft else []),
                     _pct(s.sr_new, s.sr_new_ci95), _pct(s.sr_old, s.sr_old_ci95), f"{s.train_seconds:.0f} s"])
    return header, rows


def _flatten(d: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """Nested hyper-parameter dicts as dotted names: {"paper": {"lr": 3e-4}} -> [("paper.lr", 3e-4)]."""
    out: list[tuple[str, Any]] = []
    for key, value in d.items():
        name = f"{prefix}{key}"
        out += _flatten(value, f"{name}.") if isinstance(value, Mapping) and value else [(name, value)]
    return out


def report_markdown(run: RunResults) -> str:
    """The report.md text of one run (plots referenced by their file names)."""
    run.finalize()
    memory = run.memory
    lines = _header(run)
    lines += ["", "## Summary", "",
              *_table(["", "SR", "SPL"], [["Avg (mean over stages)", _pct(run.avg.sr, run.avg.sr_ci95),
                                          _pct(run.avg.spl, run.avg.spl_ci95)],
                                         ["Last (final stage)", _pct(run.last.sr, run.last.sr_ci95),
                                          _pct(run.last.spl, run.last.spl_ci95)]]),
              "", INTERVAL_NOTE, "",
              f"- Forgetting: {_pct(run.forgetting)} SR points (per category seen before the last stage: best "
              "earlier SR minus final SR, averaged).",
              f"- Memory kept between stages: feature buffer {format_bytes(memory.buffer_bytes)}, raw replay "
              f"{format_bytes(memory.raw_replay_bytes)}"
              + ("." if memory.model_bytes is None else f", model copies {format_bytes(memory.model_bytes)}."),
              f"- Training time: {sum(s.train_seconds for s in run.stages):.0f} s over {len(run.stages)} stages.",
              "", "## Per stage", "", *_table(*_stage_rows(run)), "",
              f"![SR (solid) and SPL (dashed) per stage]({SR_SPL_PNG})", "",
              f"![SR on old and new categories per stage]({OLD_NEW_PNG})", "",
              "## SR per stage and category", "",
              "SR (%) of each category after each stage with its Wilson 95 % interval; `-` where the category is "
              "not yet seen.", ""]
    matrix = run.sr_matrix
    lines += _table(["Stage", *matrix.categories],
                    [[f"Stage {k}", *[_pct(v, s.per_category[c].sr_ci95 if c in s.per_category else None)
                                      for c, v in zip(matrix.categories, row, strict=True)]]
                     for k, (s, row) in enumerate(zip(run.stages, matrix.sr, strict=True), start=1)])
    lines += ["", f"![SR per stage and category]({SR_MATRIX_PNG})", ""]
    breakdown = run_breakdown([s.extra.get("timing_s") for s in run.stages])
    if breakdown is not None:
        lines += ["## Where the time went", "", *format_breakdown(breakdown), ""]
    if run.hyperparameters:
        lines += ["## Hyper-parameters", "",
                  *_table(["name", "value"], [[k, f"`{json.dumps(v, default=str)}`"]
                                              for k, v in _flatten(run.hyperparameters)]), ""]
    return "\n".join(lines)


def write_report(run_dir: str | Path) -> Path:
    """Read `run_dir/results.json`, write `report.md` and its three PNGs beside it; returns report.md's path."""
    run_dir = Path(run_dir)
    run = load_results(run_dir)
    plot_sr_spl([run], run_dir / SR_SPL_PNG)
    plot_old_new(run, run_dir / OLD_NEW_PNG)
    plot_sr_matrix(run, run_dir / SR_MATRIX_PNG)
    return atomic_write_text(run_dir / REPORT_FILE, report_markdown(run))


def _stage_cell(bootstrap: Bootstrap, curve: _Curve, index: int, which: str) -> str:
    try:
        estimate = bootstrap.estimate(curve.runs, stage_statistic(index, "sr", which))
    except MissingEpisodes:  # no old categories at the first stage
        return MISSING
    return _pct(estimate.value, estimate.ci)


def _seed_rows(curves: Sequence[_Curve]) -> list[list[str]]:
    rows = []
    for curve in curves:
        for run in sorted(curve.runs, key=lambda r: r.seed):
            rows.append([curve.label, str(run.seed), _pct(run.avg.sr, run.avg.sr_ci95),
                         _pct(run.avg.spl, run.avg.spl_ci95), _pct(run.last.sr, run.last.sr_ci95),
                         _pct(run.last.spl, run.last.spl_ci95), _pct(run.forgetting)])
    return rows


def comparison_markdown(runs: Sequence[RunResults], benchmark_md: str) -> str:
    """The comparison.md text: benchmark table, then per (split, arch) SR on new and old categories per stage and
    method (means over seeds, intervals over episodes and seeds) and one row per run (seed)."""
    lines = ["# Comparison", "", f"{len(runs)} runs.", "", "## Benchmark", "", benchmark_md.strip(), "",
             f"![SR (solid) and SPL (dashed) per stage]({SR_SPL_PNG})", "", INTERVAL_NOTE, ""]
    bootstrap = Bootstrap()
    for (split, arch), curves in _panels(runs).items():
        stages = max((c.stages for c in curves), key=len)
        header = ["Method", *[f"Stage {k}" for k in stages]]
        lines += [f"## {split.upper()}-{ARCH_LABELS.get(arch, arch)}", ""]
        for title, which in (("SR on new categories", "new"), ("SR on old categories", "old")):
            rows = [[c.label + (f" ({c.seeds} seeds)" if c.seeds > 1 else ""),
                     *[_stage_cell(bootstrap, c, k, which) for k in range(len(c.stages))],
                     *[MISSING] * (len(stages) - len(c.stages))]
                    for c in curves]
            lines += [f"### {title}", "", *_table(header, rows), ""]
        lines += ["### Per seed", "", *_table(["Method", "Seed", "Avg SR", "Avg SPL", "Last SR", "Last SPL",
                                               "Forgetting"], _seed_rows(curves)), ""]
    return "\n".join(lines)


def write_comparison_report(run_dirs: Sequence[str | Path], out_dir: str | Path) -> Path:
    """Overlay several runs: `out_dir/sr_spl.png` (one colour per method), `benchmark.md` / `.csv` and
    `comparison.md` (returned)."""
    if not run_dirs:
        raise ResultsError("write_comparison_report: no run folders given")
    out_dir = Path(out_dir)
    runs = [load_results(d) for d in run_dirs]
    write_benchmark_table(runs, out_dir)
    plot_sr_spl(runs, out_dir / SR_SPL_PNG)
    benchmark_md, _ = benchmark_table(runs)
    return atomic_write_text(out_dir / COMPARISON_FILE, comparison_markdown(runs, benchmark_md))

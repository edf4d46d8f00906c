"""The paper-style benchmark table (Tables 2-5): methods x archs, each with Avg SR / SPL and Last SR / SPL.

Rows are methods in the paper's order (`continual.strategies.METHODS`: finetune, lora, lwf, merge, replay,
cnav, joint), then C-Nav ablations (`continual.strategies.ABLATIONS` order); column groups are the archs
(`agents.registry.ARCHS`). One table per (split, preset); a learning order other than 1-2-3-4 is a row of
its own ("C-Nav [order 4-3-2-1]"); several seeds of one cell are averaged. Every value carries its 95 %
interval, a bootstrap over the cell's evaluation episodes and seeds (`continual.intervals`): markdown shows
"mean ± h" (h the larger distance from the mean to a bound), the CSV the bounds. Missing cells are "-" in
markdown and empty in the CSV; the best mean of each markdown column (as displayed, ties included) is bold.

Examples:
    >>> from continual.benchmark_table import benchmark_table, find_results
    >>> markdown, csv_text = benchmark_table(find_results("runs"))  # doctest: +SKIP
"""

from __future__ import annotations

import csv
import io
from collections.abc import Iterable, Sequence
from pathlib import Path

from agents.registry import ARCHS
from cnav_sapien.fileio import atomic_write_text
from continual.intervals import Bootstrap, Estimate, avg_statistic, format_pm, last_statistic
from continual.results import RESULTS_FILE, ResultsError, RunResults, load_results
from continual.strategies import ABLATIONS, METHODS

METHOD_LABELS: dict[str, str] = {"finetune": "Finetuning", "lora": "LoRA", "lwf": "LwF", "merge": "Merge",
                                 "replay": "DP", "cnav": "C-Nav", "joint": "Joint"}
ABLATION_LABELS: dict[str, str] = {"no_kd": "w/o KD", "no_fr": "w/o FP", "full": "Full", "uniform": "Uniform",
                                   "lof": "Adaptive", "cluster": "Cluster", "frozen_encoder": "frozen encoder"}
ARCH_LABELS: dict[str, str] = {"rnn": "RNN", "transformer": "Trans", "bev": "Bev", "llm": "LLM"}
COLUMNS: tuple[tuple[str, str], ...] = (("avg", "sr"), ("avg", "spl"), ("last", "sr"), ("last", "spl"))
"""the four cells of each arch group: (Avg | Last, SR | SPL)"""
MISSING = "-"

Cell = tuple[Estimate, Estimate, Estimate, Estimate, int]
"""Avg SR, Avg SPL, Last SR, Last SPL (means over seeds, with intervals) and the number of seeds"""
STATISTICS = {"avg": avg_statistic, "last": last_statistic}


Row = tuple[str, tuple[str, ...], tuple[int, ...]]
"""a table row: (method, ablations, stage order)"""


def run_row(run: RunResults) -> Row:
    return run.method, tuple(run.ablations), tuple(run.stage_order)


def row_key(method: str, ablations: Sequence[str], order: Sequence[int] = ()) -> tuple:
    """Sort key of a table row: plain methods in METHODS order, then ablation rows; unknown names last;
    a non-default learning order right after its default-order row."""
    def index(names: Sequence[str], name: str) -> int:
        return names.index(name) if name in names else len(names)
    return (1 if ablations else 0, index(METHODS, method), tuple(index(ABLATIONS, a) for a in ablations),
            method, tuple(ablations), list(order) != sorted(order), tuple(order))


def row_label(method: str, ablations: Sequence[str], order: Sequence[int] = ()) -> str:
    """Display name of a row: "C-Nav", "DP", "C-Nav w/o KD", "C-Nav (Uniform)", "C-Nav [order 4-3-2-1]"..."""
    label = METHOD_LABELS.get(method, method)
    for name in ablations:
        text = ABLATION_LABELS.get(name, name)
        label += f" {text}" if text.startswith("w/o") else f" ({text})"
    if list(order) != sorted(order):
        label += f" [order {'-'.join(str(k) for k in order)}]"
    return label


def _group(results: Iterable[RunResults]) -> dict[tuple[str, str], dict[Row, dict[str, Cell]]]:
    """{(split, preset): {row: {arch: cell}}}, tables sorted by name, rows in `row_key` order."""
    runs: dict[tuple[str, str], dict[Row, dict[str, list[RunResults]]]] = {}
    for run in results:
        if run.avg is None or run.last is None:
            run.finalize()
        rows = runs.setdefault((run.split, run.preset), {})
        rows.setdefault(run_row(run), {}).setdefault(run.arch, []).append(run)
    grouped: dict[tuple[str, str], dict[Row, dict[str, Cell]]] = {}
    bootstrap = Bootstrap()
    for table, rows in sorted(runs.items()):
        grouped[table] = {}
        for key in sorted(rows, key=lambda row: row_key(*row)):
            cells = {}
            for arch, seeds in rows[key].items():
                values = [bootstrap.estimate(seeds, STATISTICS[part](metric)) for part, metric in COLUMNS]
                cells[arch] = (*values, len(seeds))
            grouped[table][key] = cells
    return grouped


def _archs(grouped: dict[tuple[str, str], dict[Row, dict[str, Cell]]]) -> list[str]:
    """ARCHS, plus any other arch a run names (after them), so no result is silently dropped."""
    seen = {arch for rows in grouped.values() for cells in rows.values() for arch in cells}
    return [*ARCHS, *sorted(seen - set(ARCHS))]


def _markdown_table(split: str, preset: str, rows: dict[Row, dict[str, Cell]], archs: list[str]) -> str:
    header = ["Method"] + [f"{ARCH_LABELS.get(a, a)} {part.capitalize()} {metric.upper()}"
                           for a in archs for part, metric in COLUMNS]
    shown = {key: {a: [f"{v.value:.1f}" for v in cells[a][:4]] for a in cells} for key, cells in rows.items()}
    best: dict[tuple[str, int], float] = {}
    for cells in shown.values():
        for arch, values in cells.items():
            for i, text in enumerate(values):
                best[arch, i] = max(best.get((arch, i), float("-inf")), float(text))
    lines = [f"### {split.upper()} ({preset} preset)", "",
             "| " + " | ".join(header) + " |", "|" + "|".join([":---"] + [":---:"] * (len(header) - 1)) + "|"]
    for row, cells in shown.items():
        out = [row_label(*row)]
        for arch in archs:
            for i in range(len(COLUMNS)):
                if arch not in cells:
                    out.append(MISSING)
                else:
                    text = cells[arch][i]
                    estimate = rows[row][arch][i]
                    shown_text = format_pm(float(text), estimate.ci)
                    out.append(shown_text.replace(text, f"**{text}**", 1) if float(text) == best[arch, i]
                               else shown_text)
        lines.append("| " + " | ".join(out) + " |")
    seeds = [cells[a][4] for cells in rows.values() for a in cells]
    seeds_text = str(min(seeds)) if min(seeds) == max(seeds) else f"{min(seeds)}-{max(seeds)}"
    averaged = " (averaged)" if max(seeds) > 1 else ""
    lines += ["", f"Avg: mean over stages; Last: final stage; SR / SPL in %. Seeds per cell: {seeds_text}{averaged}; "
                  "± 95 % interval (bootstrap over evaluation episodes and seeds; the larger distance to a bound, "
                  "bounds in benchmark.csv); best mean per column in bold."]
    return "\n".join(lines)


def benchmark_table(results: Sequence[RunResults]) -> tuple[str, str]:
    """The benchmark table of `results` as (markdown, csv); one markdown table per (split, preset)."""
    if not results:
        raise ResultsError("benchmark_table: no results given")
    grouped = _group(results)
    archs = _archs(grouped)
    markdown = "\n\n".join(_markdown_table(split, preset, rows, archs)
                           for (split, preset), rows in grouped.items()) + "\n"
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["split", "preset", "method", "ablations", "stage_order", "label"]
                    + [f"{a}_{part}_{metric}" for a in archs for part, metric in COLUMNS]
                    + [f"{a}_{part}_{metric}_ci95_{end}" for a in archs for part, metric in COLUMNS
                       for end in ("low", "high")]
                    + [f"{a}_seeds" for a in archs])
    for (split, preset), rows in grouped.items():
        for (method, ablations, order), cells in rows.items():
            values = [f"{cells[a][i].value:.4f}" if a in cells else "" for a in archs for i in range(len(COLUMNS))]
            bounds = [f"{getattr(cells[a][i], end):.4f}" if a in cells and cells[a][i].low is not None else ""
                      for a in archs for i in range(len(COLUMNS)) for end in ("low", "high")]
            writer.writerow([split, preset, method, "+".join(ablations), "-".join(str(k) for k in order),
                             row_label(method, ablations, order), *values, *bounds,
                             *[cells[a][4] if a in cells else 0 for a in archs]])
    return markdown, buffer.getvalue()


def write_benchmark_table(results: Sequence[RunResults], out_dir: str | Path) -> tuple[Path, Path]:
    """Write `benchmark.md` and `benchmark.csv` into `out_dir` atomically; returns their paths."""
    markdown, csv_text = benchmark_table(results)
    out_dir = Path(out_dir)
    return (atomic_write_text(out_dir / "benchmark.md", "# Benchmark\n\n" + markdown),
            atomic_write_text(out_dir / "benchmark.csv", csv_text))


def find_results(root: str | Path) -> list[RunResults]:
    """Every `<root>/<run>/results.json`, loaded and validated, in path order."""
    return [load_results(path) for path in sorted(Path(root).glob(f"*/{RESULTS_FILE}"))]

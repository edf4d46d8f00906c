"""The committed benchmark as a figure: SR after each stage per method, on all categories seen so far and on
the old ones, mean over seeds with its 95 % interval (the numbers of README's results table).

    >>> from continual.benchmark_plot import plot_benchmark
    >>> plot_benchmark(method_summaries(find_runs("benchmarks/hm3d-small")),
    ...                "benchmarks/hm3d-small/sr_per_stage.png")  # doctest: +SKIP

Why a figure beside the table: ten methods times four stages is forty cells of "mean ± half-width", and
whether two curves are told apart is a question of overlapping intervals, which one sees at a glance.
The PNG carries a digest of the numbers it plots (`figure_digest`), so a test can tell a figure that is stale
against the committed runs from a current one without comparing pixels (matplotlib's bytes vary by version).
"""

from __future__ import annotations

import hashlib
import io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from cnav_sapien.fileio import atomic_write_bytes
from continual.benchmark_table import ARCH_LABELS, method_tables
from continual.report import method_colours

DIGEST_KEY = "cnav-benchmark-digest"  # PNG text chunk holding `summaries_digest` of the plotted numbers
DPI = 110
ZERO_SHOT_DASHES = ("--", ":", "-.")  # one line style per agent that learns nothing (grey)
PANELS = (("sr", "SR on all categories seen so far"), ("sr_old", "SR on the old categories"))


def _plotted(methods: Sequence[Mapping]) -> list[dict]:
    """What the figure shows of each method summary: its table, label, seeds and per-stage SR estimates."""
    return [{"table": [m["split"], m["preset"], m["arch"]], "label": m["label"], "seeds": list(m["seeds"]),
             "stages": [{key: s.get(key) for key, _ in PANELS} for s in m["stages"]]} for m in methods]


def summaries_digest(methods: Sequence[Mapping], zero_shot: Sequence[Mapping] = ()) -> str:
    """sha256 of the numbers `plot_benchmark` draws from `methods` (`benchmark_table.method_summaries`) and
    `zero_shot` (`baseline_records.zero_shot_summaries`)."""
    drawn = {"methods": _plotted(methods), "zero_shot": [[z["name"], list(z["stage_sr"])] for z in zero_shot]}
    text = json.dumps(drawn, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def figure_digest(path: str | Path) -> str | None:
    """The digest a figure of `plot_benchmark` was drawn from, None for a PNG without one."""
    from PIL import Image

    with Image.open(path) as image:
        return image.text.get(DIGEST_KEY)


def _bounds(estimate: Mapping) -> tuple[float, float]:
    """An estimate's 95 % interval, or its mean twice where it has none (a single episode)."""
    return tuple(estimate["interval"]) if estimate["interval"] else (estimate["mean"], estimate["mean"])


def plot_benchmark(methods: Sequence[Mapping], path: str | Path, zero_shot: Sequence[Mapping] = ()) -> Path:
    """One row of two panels per (split, preset, arch): SR after each stage on all seen categories and on the
    old ones, a line per method through its mean over seeds with the 95 % interval as error bars (methods
    shifted a little sideways so that their bars do not hide each other). `zero_shot` (agents that learn
    nothing per stage, of the same split and preset) are grey dashed lines on the all-categories panels: the
    floor a continual method has to clear. Needs at least one method."""
    if not methods:
        raise ValueError("plot_benchmark: no method summaries to plot (no finished run)")
    tables = method_tables(methods)
    colours = method_colours(list(dict.fromkeys(m["label"] for m in methods)))
    fig = Figure(figsize=(11.0, 3.8 * len(tables) + 0.9))
    axes = fig.subplots(len(tables), len(PANELS), squeeze=False)
    for row, ((split, preset, arch), rows) in zip(axes, tables.items(), strict=True):
        highs = [_bounds(e)[1] for m in rows for s in m["stages"] for e in (s.get(key) for key, _ in PANELS)
                 if e is not None]
        highs += [sr for z in zero_shot for sr in z["stage_sr"]]
        top = min(100, 10 * int(np.ceil((max(highs, default=50.0) + 5) / 10)))
        shifts = np.linspace(-0.18, 0.18, len(rows)) if len(rows) > 1 else np.zeros(1)
        for ax, (key, title) in zip(row, PANELS, strict=True):
            for shift, m in zip(shifts, rows, strict=True):
                points = [(k, s[key]) for k, s in enumerate(m["stages"], start=1) if s.get(key) is not None]
                if not points:
                    continue
                x = np.array([k for k, _ in points], dtype=float) + shift
                mean = np.array([e["mean"] for _, e in points])
                low, high = np.array([_bounds(e) for _, e in points]).T
                ax.errorbar(x, mean, yerr=np.vstack([mean - low, high - mean]), fmt="-o", markersize=4, lw=1.5,
                            elinewidth=1, capsize=2, color=colours[m["label"]],
                            label=f"{m['label']} ({len(m['seeds'])} seed{'s' if len(m['seeds']) != 1 else ''})")
            for i, z in enumerate(zero_shot if key == "sr" else ()):
                ax.plot(range(1, len(z["stage_sr"]) + 1), z["stage_sr"], ZERO_SHOT_DASHES[i % len(ZERO_SHOT_DASHES)],
                        color="grey", lw=1.2, label=f"{z['name']}, learns nothing")
            stages = sorted({k for m in rows for k in range(1, len(m["stages"]) + 1)})
            ax.set_xticks(stages, [f"Stage {k}" for k in stages])
            ax.set_title(f"{split.upper()}-{ARCH_LABELS.get(arch, arch)}, {preset}: {title}", fontsize=10)
            ax.set_ylabel("SR (%)")
            ax.set_ylim(0, top)
            ax.grid(alpha=0.3)
        handles, names = row[0].get_legend_handles_labels()
        row[0].legend(handles, names, fontsize=8, frameon=False, loc="upper right")
    fig.suptitle("Mean over seeds, bars: 95 % interval (bootstrap over episodes and seeds)", fontsize=9, y=0.995)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=DPI, metadata={DIGEST_KEY: summaries_digest(methods, zero_shot)})
    return atomic_write_bytes(Path(path), buffer.getvalue())

"""The paper-style benchmark table (Tables 2-5): methods x archs, each with Avg SR / SPL and Last SR / SPL.

Rows are methods in the paper's order (`continual.strategies.METHODS`: finetune, lora, lwf, merge, replay,
cnav, joint), then C-Nav ablations (`continual.strategies.ABLATIONS` order); column groups are the archs
(`agents.registry.ARCHS`). One table per (split, preset); a learning order other than 1-2-3-4 is a row of
its own ("C-Nav [order 4-3-2-1]"); several seeds of one cell are averaged. Every value carries its 95 %
interval, a bootstrap over the cell's evaluation episodes and seeds (`continual.intervals`): markdown shows
"mean ± h" (h the larger distance from the mean to a bound), the CSV the bounds. Missing cells are "-" in
markdown and empty in the CSV; the best mean of each markdown column (as displayed, ties included) is bold.

The committed benchmark (`benchmarks/<split>-<preset>/<run>/`, `continual.benchmark_commit`, or today's runs/
layout, the same `<run>/results.json`): `method_summaries` groups runs by (split, preset, arch, method row) with
their seeds, `claims_by_arch` decides the paper's five claims (`continual.claims`), `benchmark_document` is what
`scripts/benchmark_table.py --json` prints and `readme_benchmark_block` README's generated block.

Examples:
    >>> from continual.benchmark_table import benchmark_table, find_results
    >>> markdown, csv_text = benchmark_table(find_results("runs"))  # doctest: +SKIP
"""

from __future__ import annotations

import csv
import io
import json
import statistics
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

from agents.registry import ARCHS
from cnav_sapien.fileio import atomic_write_text
from continual.baseline_records import zero_shot_summaries
from continual.claims import Claim, entry_name, evaluate_claims
from continual.intervals import Bootstrap, Estimate, avg_statistic, format_pm, last_statistic, stage_statistic
from continual.results import RESULTS_FILE, ResultsError, RunResults, load_results
from continual.strategies import ABLATIONS, METHODS
from continual.timing import TIMING_HEADER, breakdown_of, timing_row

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


# ---- the committed benchmark: methods with their seeds, the paper's claims, README's block -----------------
# the figure `benchmark_plot.plot_benchmark` draws into a benchmark folder and README's block shows; named here,
# beside the block, so that the table module never imports the plotting one (which imports it)
BENCHMARK_PNG = "sr_per_stage.png"
README_BLOCK = "continual-benchmark"
"""README's markers: <!-- continual-benchmark:start --> ... <!-- continual-benchmark:end -->"""
NamedRun = tuple[str, RunResults]
"""(run folder name, its results)"""


def find_runs(root: str | Path) -> list[NamedRun]:
    """Every `<root>/<run>/results.json` (committed runs under benchmarks/<split>-<preset>/ and the runs/
    layout alike) with its folder name, loaded and validated, in path order; none for a missing folder."""
    return [(path.parent.name, load_results(path)) for path in sorted(Path(root).glob(f"*/{RESULTS_FILE}"))]


def episode_houses(root: str | Path) -> dict[str, int]:
    """{episode id: house seed} of every episode in the stage evaluation records (`stage_<k>/evaluation.json`)
    of the run folders under `root`: what `continual.intervals.HouseBootstrap` resamples by. An episode listed
    with two houses raises `ResultsError` (the runs were not evaluated on the same episodes)."""
    houses: dict[str, int] = {}
    for path in sorted(Path(root).glob("*/stage_*/evaluation.json")):
        for episode in json.loads(path.read_text()).get("episodes", []):
            key, house = episode["episode_id"], int(episode["house_seed"])
            if houses.setdefault(key, house) != house:
                raise ResultsError(f"{path}: episode {key} in house {house}, elsewhere in house {houses[key]}")
    return houses


def _estimate_json(e: Estimate | None) -> dict | None:
    """The mean unrounded: the tables round it once, as the claims' text does (a mean rounded to 2 decimals
    first, 26.049999 -> 26.05, printed 26.1 where the claims table printed 26.0)."""
    return None if e is None else {"mean": e.value, "interval": e.ci}


def method_summaries(runs: Sequence[NamedRun]) -> list[dict]:
    """One entry per (split, preset, arch, method row), tables and archs sorted, rows in `row_key` order: its
    seeds and run folders, and the mean over seeds with its 95 % interval (episodes and seeds) of Avg and Last
    SR / SPL and of each stage's SR, SPL, new- and old-category SR. Two runs of one entry with the same seed,
    or with different stage counts, are a `ResultsError` (the folder names say which)."""
    groups: dict[tuple, list[NamedRun]] = {}
    for name, run in runs:
        if run.avg is None:
            run.finalize()
        groups.setdefault((run.split, run.preset, run.arch, run_row(run)), []).append((name, run))
    archs = list(ARCHS)

    def order(key: tuple) -> tuple:
        split, preset, arch, row = key
        return split, preset, archs.index(arch) if arch in archs else len(archs), arch, row_key(*row)

    bootstrap = Bootstrap()
    out = []
    for key in sorted(groups, key=order):
        split, preset, arch, (method, ablations, stage_order) = key
        named = sorted(groups[key], key=lambda item: item[1].seed)
        seeds = [run.seed for _, run in named]
        entry = entry_name(method, ablations)
        if len(set(seeds)) != len(seeds):
            twice = sorted({s for s in seeds if seeds.count(s) > 1})
            names = ", ".join(n for n, r in named if r.seed == twice[0])
            raise ResultsError(f"{arch} {entry}: seed {twice[0]} twice ({names})")
        stage_counts = {len(run.stages) for _, run in named}
        if len(stage_counts) > 1:
            names = ", ".join(n for n, _ in named)
            raise ResultsError(f"{arch} {entry}: runs with different numbers of stages ({names})")
        group = [run for _, run in named]

        def estimate(statistic, group=group) -> dict | None:
            return _estimate_json(bootstrap.estimate(group, statistic))
        stages = []
        for k, stage in enumerate(group[0].stages):
            stages.append({"stage": stage.stage, "sr": estimate(stage_statistic(k)),
                           "spl": estimate(stage_statistic(k, "spl")),
                           "sr_new": estimate(stage_statistic(k, "sr", "new")),
                           "sr_old": estimate(stage_statistic(k, "sr", "old")) if k else None})
        out.append({"method": entry, "label": row_label(method, ablations, stage_order), "arch": arch,
                    "split": split, "preset": preset, "stage_order": list(stage_order), "seeds": seeds,
                    "runs": [name for name, _ in named], "wall_min": _wall_minutes(group),
                    **{part: {metric: estimate(STATISTICS[part](metric)) for metric in ("sr", "spl")}
                       for part in ("avg", "last")},
                    "stages": stages})
    return out


def _wall_minutes(group: Sequence[RunResults]) -> dict | None:
    """The wall time of the entry's runs that recorded it (`continual.timing.breakdown_of`), in minutes: median,
    fewest, most, and how many runs; None when none did. Why a range: the grid's 2-core machines differ ~3x."""
    walls = [b["wall_s"] / 60 for run in group if (b := breakdown_of(run)) is not None]
    if not walls:
        return None
    return {"median": round(statistics.median(walls), 1), "low": round(min(walls), 1),
            "high": round(max(walls), 1), "runs": len(walls)}


def claims_by_arch(runs: Sequence[NamedRun], boot: Bootstrap | None = None
                   ) -> list[tuple[str | None, str | None, Claim]]:
    """(split, preset, claim): the paper's five claims (`continual.claims`) for every (split, preset, arch) that
    has runs; without any run, the five for no split, preset and arch, each unmeasured. `boot`: the resampling
    (default: episodes and seeds)."""
    results = [run for _, run in runs]
    tables = sorted({(r.split, r.preset, r.arch) for r in results},
                    key=lambda t: (t[0], t[1], ARCHS.index(t[2]) if t[2] in ARCHS else len(ARCHS), t[2]))
    if not tables:
        return [(None, None, claim) for claim in evaluate_claims([], None)]
    return [(split, preset, claim) for split, preset, arch in tables
            for claim in evaluate_claims([r for r in results if (r.split, r.preset) == (split, preset)], arch,
                                         split=split, boot=boot)]


def benchmark_document(runs: Sequence[NamedRun], source: str) -> dict:
    """What `benchmark_table.py --json` prints: {"runs": source, "methods": [...], "claims": [...]}, the
    methods from `method_summaries` and the claims from `claims_by_arch` (each `Claim.to_json`, with its split
    and preset)."""
    claims = [{**claim.to_json(), "split": split, "preset": preset} for split, preset, claim in claims_by_arch(runs)]
    return {"runs": source, "methods": method_summaries(runs), "claims": claims}


def _pm(e: dict | None) -> str:
    return "-" if e is None else format_pm(e["mean"], e["interval"])


def _paper_label(arch: str | None) -> str:
    return "the mean of its 4 archs" if arch is None else ARCH_LABELS.get(arch, arch)


def claims_markdown(claims: Sequence[Claim]) -> str:
    """The claims table: `# | claim | arch | paper (HM3D) | ours, mean ± 95 % | verdict`."""
    lines = ["| # | claim | arch | paper (HM3D) | ours, mean ± 95 % | verdict |", "|---|---|---|---|---|---|"]
    for c in claims:
        arch = "-" if c.arch is None else ARCH_LABELS.get(c.arch, c.arch)
        lines.append(f"| {c.number} | {c.claim} | {arch} | {c.paper} | {c.ours} | **{c.verdict}** |")
    return "\n".join(lines)


def method_tables(methods: Sequence[Mapping]) -> dict[tuple[str, str, str], list[Mapping]]:
    """`method_summaries` grouped by (split, preset, arch), in their order: one results table (or figure row)
    each."""
    tables: dict[tuple[str, str, str], list[Mapping]] = {}
    for m in methods:
        tables.setdefault((m["split"], m["preset"], m["arch"]), []).append(m)
    return tables


def results_markdown(methods: Sequence[dict], zero_shot: Sequence[Mapping] = ()) -> str:
    """One table per (split, preset, arch) of `method_summaries`: seeds, SR after each stage, old-category SR,
    Avg and Last SR / SPL, each the mean over seeds ± its 95 % interval, and a run's wall time (median and
    range over the seeds). `zero_shot` (`continual.baseline_records.zero_shot_summaries` of the same split and
    preset): the agents that learn nothing per stage, as rows under the methods of every table (their
    intervals are in the baselines table)."""
    blocks = []
    for (split, preset, arch), rows in method_tables(methods).items():
        lines = [f"{split.upper()}-{ARCH_LABELS.get(arch, arch)}, `{preset}` preset:", "",
                 "| method | seeds | SR after each stage | old-category SR after stage 2, 3, ... | Avg SR | Avg SPL "
                 "| Last SR | Last SPL | wall time per run, min (range) |", "|---|---|---|---|---|---|---|---|---|"]
        for m in rows:
            wall = m.get("wall_min")
            lines.append(f"| {m['label']} | {', '.join(str(s) for s in m['seeds'])} "
                         f"| {' / '.join(_pm(s['sr']) for s in m['stages'])} "
                         f"| {' / '.join(_pm(s['sr_old']) for s in m['stages'][1:]) or '-'} "
                         f"| {_pm(m['avg']['sr'])} | {_pm(m['avg']['spl'])} | {_pm(m['last']['sr'])} "
                         f"| {_pm(m['last']['spl'])} | {_wall_cell(wall)} |")
        for z in zero_shot:
            lines.append(f"| {z['name']}, learns nothing (`benchmarks/baselines/{z['record']}`) | - "
                         f"| {' / '.join(f'{sr:.1f}' for sr in z['stage_sr'])} | - | {z['avg_sr']:.1f} | - "
                         f"| {z['last_sr']:.1f} | - | - |")
        blocks.append("\n".join(lines))
    return "\n\n".join(blocks)


def _wall_cell(wall: dict | None) -> str:
    if wall is None:
        return "-"
    median = f"{wall['median']:.0f}"
    return median if wall["runs"] == 1 else f"{median} ({wall['low']:.0f}–{wall['high']:.0f})"


def run_commands(root: str | Path) -> dict[str, str]:
    """{run folder name: the command that made it} for the runs under `root` that hold a `command.txt`
    (`continual.benchmark_commit.COMMAND_FILE`, written by `commit_run`)."""
    from continual.benchmark_commit import COMMAND_FILE

    return {path.parent.name: path.read_text().strip() for path in sorted(Path(root).glob(f"*/{COMMAND_FILE}"))}


def median_timed_run(runs: Sequence[NamedRun]) -> list[NamedRun]:
    """The timed run of median wall time among `runs` (the lower one of an even count), as a one-item list
    (empty when no run recorded its timing). Why one run: README shows what a run costs and where its time
    goes with the command that made it; the results table gives each method's median and range, and the
    folder's index (`benchmark_commit`) every run's breakdown."""
    timed = sorted(_timed(runs), key=lambda named: breakdown_of(named[1])["wall_s"])
    return [timed[(len(timed) - 1) // 2]] if timed else []


def _timed(runs: Sequence[NamedRun]) -> list[NamedRun]:
    """The runs that recorded their timing (`continual.timing.breakdown_of`), in their order."""
    return [(name, run) for name, run in runs if breakdown_of(run) is not None]


def timing_markdown(runs: Sequence[NamedRun], commands: Mapping[str, str] | None = None) -> str:
    """Where each run's time went (`timing_row`), one row per run that recorded it, then each shown run's
    command. Empty when no run recorded its timing."""
    rows = [(name, row) for name, run in runs if (row := timing_row(name, run)) is not None]
    if not rows:
        return ""
    lines = [*TIMING_HEADER, *(row for _, row in rows)]
    shown = {name: commands[name] for name, _ in rows if commands and name in commands}
    if shown:
        lines += ["", *[f"- `{name}`: `{command}`" for name, command in shown.items()]]
    return "\n".join(lines)


def readme_benchmark_block(runs: Sequence[NamedRun], source: str, *, split: str = "hm3d",
                           preset: str = "small", baselines: Sequence[Mapping] = (),
                           commands: Mapping[str, str] | None = None) -> str:
    """README's generated block for the committed runs of (split, preset) in `source`: the results tables (with
    the `baselines` records' agents that learn nothing per stage as rows), the figure of the same numbers
    (`continual.benchmark_plot`, drawn into `source` by `benchmark_table.py --write-readme`), where the median
    run's time went (with `commands`, its command: `run_commands`) and the claims table;
    with no runs it says the grid is unmeasured. A run of another split or preset there is a
    `ResultsError` (a `tiny` run is never shown as a `small` result)."""
    stray = [name for name, run in runs if (run.split, run.preset) != (split, preset)]
    if stray:
        raise ResultsError(f"{source} is for {split} / {preset} runs, but holds {', '.join(stray)} "
                           f"(another split or preset)")
    command = f"python scripts/benchmark_table.py --runs {source} --write-readme"
    methods = method_summaries(runs)
    lines = [f"Generated from the committed runs in `{source}/` ([what is there]({source}/README.md)) by `{command}`; "
             "mean over seeds ± 95 % interval (bootstrap over evaluation episodes and seeds; `--resample houses` "
             "draws the evaluation houses instead, [docs/results.md](docs/results.md)); SR / SPL in %.", ""]
    if methods:
        lines += [results_markdown(methods, zero_shot_summaries(baselines, split=split, preset=preset)), "",
                  f"![SR after each stage per method, on all and on old categories, mean over seeds with 95 % "
                  f"intervals]({source}/{BENCHMARK_PNG})", ""]
    else:
        lines += [f"**No run is committed under `{source}/` yet: the {split} `{preset}` grid is unmeasured, and so "
                  "is every claim below.**", ""]
    timing = timing_markdown(median_timed_run(runs), commands)
    if timing:
        lines += [f"Where a run's time goes: the committed run of median wall time (of {len(_timed(runs))} timed; "
                  "printed by `run_stages.py` at its end and in its `report.md`; every run's in "
                  f"[the folder's index]({source}/README.md); issue 21's target: 45 min for a run with 25 "
                  "evaluation episodes per category), on a 2-core machine:", "", timing, ""]
    claims = [claim for _, _, claim in claims_by_arch(runs)]
    lines += ["The paper's claims (verdict by the 95 % interval of the difference the claim rests on: **holds** "
              "above 0, **fails** below, **undecided** across 0, **unmeasured** without the runs it needs; paper "
              f"values for {', '.join(sorted({_paper_label(c.arch) for c in claims}))}; `continual/claims.py`):",
              "", claims_markdown(claims)]
    return "\n".join(lines)

"""Plain-text tables that the scripts print (the Markdown report is `continual/report.py`), and the generated
blocks of README (between `<!-- <name>:start -->` and `<!-- <name>:end -->`) that scripts replace and tests
compare with what the committed records give."""

from __future__ import annotations


def block_markers(name: str) -> tuple[str, str]:
    return f"<!-- {name}:start -->", f"<!-- {name}:end -->"


def generated_block(text: str, name: str) -> str:
    """The text between the `name` markers, stripped (ValueError naming the markers when they are missing)."""
    start, end = block_markers(name)
    if start not in text or end not in text:
        raise ValueError(f"README has no {start} ... {end} block")
    return text.split(start, 1)[1].split(end, 1)[0].strip()


def replace_generated_block(text: str, name: str, body: str) -> str:
    """`text` with the block between the `name` markers replaced by `body`."""
    generated_block(text, name)
    start, end = block_markers(name)
    before, rest = text.split(start, 1)
    return f"{before}{start}\n{body}\n{end}{rest.split(end, 1)[1]}"


def _f(v) -> str:
    return "-" if v is None else f"{v:5.1f}"


def _ci(metrics: dict, key: str) -> str:
    from continual.intervals import format_ci

    return format_ci(metrics[key], metrics.get(f"{key}_ci95"))


def format_results_table(results: dict) -> str:
    """Per-stage SR/SPL (overall, new, old), then Avg / Last (with their 95 % intervals) / forgetting of one
    run's results dict."""
    lines = [f"{results['arch']} / {results['method']} / {results['split']} / {results['preset']} "
             f"(seed {results['seed']})",
             f"{'stage':>5}  {'categories':<34} {'SR':>5} {'SPL':>5} {'SRnew':>5} {'SRold':>5}"]
    for s in results["stages"]:
        lines.append(f"{s['stage']:>5}  {', '.join(s['new_categories'])[:34]:<34} {_f(s['sr'])} {_f(s['spl'])} "
                     f"{_f(s.get('sr_new'))} {_f(s.get('sr_old'))}")
    lines.append(f"  Avg  SR {_ci(results['avg'], 'sr')}  SPL {_ci(results['avg'], 'spl')}    "
                 f"Last  SR {_ci(results['last'], 'sr')}  SPL {_ci(results['last'], 'spl')}    "
                 f"forgetting {_f(results.get('forgetting'))}   [95 % intervals]")
    return "\n".join(lines)


def format_single_stage_table(summary: dict) -> str:
    """One row per policy (the trained arch and the baselines): SR / SPL / SoftSPL overall and per category,
    then how each policy's episodes ended (`agents.evaluation.records.outcome_counts`)."""
    from agents.evaluation.records import EpisodeRecord, format_outcomes, outcome_counts

    rows = summary["results"]
    cats = sorted({c for r in rows.values() for c in r["per_category"]})
    head = f"{'policy':<12} {'SR':>5} {'SPL':>5} {'SoftSPL':>7}  " + " ".join(f"{c[:10]:>10}" for c in cats)
    lines = [f"{summary['split']} stage {summary['stage']} ({summary['preset']}): {summary['trajectories']} "
             f"demos, {summary['train_frames']} frames, {summary['train_steps']} steps in "
             f"{summary['train_seconds']} s; SR per category on the right"
             + ("; VALIDATION houses (not a benchmark number)" if summary.get("eval_house_range") == "val" else ""),
             head]
    for name, r in rows.items():
        per = " ".join(f"{_f(r['per_category'][c]['sr']):>10}" for c in cats)
        lines.append(f"{name:<12} {_f(r['sr'])} {_f(r['spl'])} {_f(r.get('soft_spl')):>7}  {per}")
    for name, r in rows.items():
        records = [EpisodeRecord(**e) for e in r.get("episodes", [])]
        lines.append(f"{name:<12} {format_outcomes(outcome_counts(records))}")
    return "\n".join(lines)

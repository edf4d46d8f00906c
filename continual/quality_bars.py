"""The continual quality bars of issue 6, checked on finished runs, with the numbers each verdict rests on.

Why a module: the README reports every bar as met or not met with its numbers; computing the verdicts here
(and printing them from `scripts/benchmark_table.py`) keeps those claims produced by the project's code rather
than by hand. The thresholds are the issue's, in one place:

- finetune forgets: its old-category SR after stage 2 is at most `FORGET_FRACTION` of its stage-1 SR;
- cnav's old-category SR at the last stage >= finetune's + `CNAV_MARGIN_POINTS`, and >= replay's;
- cnav's buffer bytes <= raw-replay bytes for the same p times `BUFFER_FRACTION`;
- cnav `no_kd` and `no_fr` each have a lower Avg SR than cnav; cnav (LOF keyframes at 50 %) >= `uniform`.

Runs are matched per arch by (method, ablations) in the default stage order; several seeds are averaged.
Each verdict also states the SR resolution (points of one episode), since with few evaluation episodes a
difference of one or two episodes is noise, and the README must say so.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from continual.results import RunResults, mean_or_none

FORGET_FRACTION = 0.5  # "far below": at most half the stage-1 SR
CNAV_MARGIN_POINTS = 15.0
BUFFER_FRACTION = 1 / 50
MET, NOT_MET, NOT_MEASURED = "met", "not met", "not measured"


@dataclass(frozen=True)
class Bar:
    claim: str
    status: str  # MET, NOT_MET or NOT_MEASURED
    numbers: str

    def markdown(self) -> str:
        return f"- **{self.claim}: {self.status}**" + (f": {self.numbers}" if self.numbers else "")


def _runs_by_entry(results: Sequence[RunResults], arch: str) -> dict[tuple[str, tuple[str, ...]], list[RunResults]]:
    entries: dict[tuple[str, tuple[str, ...]], list[RunResults]] = {}
    for run in results:
        if run.avg is None:
            run.finalize()
        if run.arch == arch and list(run.stage_order) == sorted(run.stage_order):
            entries.setdefault((run.method, tuple(run.ablations)), []).append(run)
    return entries


def old_sr(runs: Sequence[RunResults], index: int) -> float | None:
    """Mean over seeds of the old-category SR after stage `index` (0-based; None at the first stage)."""
    values = [r.stages[index].sr_old for r in runs if len(r.stages) > index]
    return None if not values or any(v is None for v in values) else mean_or_none(values)


def episode_points(run: RunResults, index: int) -> float:
    """SR points that one episode moves the old-category mean after stage `index`: 100 / (episodes of a
    category x old categories), with the smallest category's episode count."""
    stage = run.stages[index]
    names = [c for c in stage.categories if c not in stage.new_categories]
    episodes = min(stage.per_category[c].episodes for c in names)
    return 100.0 / (max(episodes, 1) * len(names))


def continual_bars(results: Sequence[RunResults], arch: str) -> list[Bar]:
    """The issue-6 bars for `arch`, each met / not met / not measured (a run it needs is missing)."""
    runs = _runs_by_entry(results, arch)
    finetune, cnav, replay = runs.get(("finetune", ())), runs.get(("cnav", ())), runs.get(("replay", ()))
    bars: list[Bar] = []

    claim = f"finetune forgets (old SR after stage 2 <= {FORGET_FRACTION:g} x stage-1 SR)"
    if finetune and len(finetune[0].stages) >= 2:
        first, after = mean_or_none([r.stages[0].sr for r in finetune]), old_sr(finetune, 1)
        ok = first > 0 and after <= FORGET_FRACTION * first
        bars.append(Bar(claim, MET if ok else NOT_MET, f"stage-1 SR {first:.1f}, old SR after stage 2 {after:.1f} "
                        f"(one episode = {episode_points(finetune[0], 1):.1f} points)"))
    else:
        bars.append(Bar(claim, NOT_MEASURED, "no finetune run with two stages"))

    last = None if not cnav else len(cnav[0].stages) - 1
    for other, name, margin in ((finetune, "finetune", CNAV_MARGIN_POINTS), (replay, "replay", 0.0)):
        claim = f"cnav old SR at the last stage >= {name}'s" + (f" + {margin:g}" if margin else "")
        if not cnav or not other or last == 0 or len(other[0].stages) != last + 1:
            bars.append(Bar(claim, NOT_MEASURED, f"needs finished cnav and {name} runs"))
            continue
        mine, theirs = old_sr(cnav, last), old_sr(other, last)
        bars.append(Bar(claim, MET if mine >= theirs + margin else NOT_MET,
                        f"{mine:.1f} vs {theirs:.1f} after stage {last + 1} "
                        f"(one episode = {episode_points(cnav[0], last):.1f} points)"))

    claim = f"cnav buffer <= 1/{round(1 / BUFFER_FRACTION)} of raw replay for the same p"
    if cnav and cnav[0].memory.raw_replay_bytes > 0:
        buffer, raw = cnav[0].memory.buffer_bytes, cnav[0].memory.raw_replay_bytes
        bars.append(Bar(claim, MET if buffer <= BUFFER_FRACTION * raw else NOT_MET,
                        f"{buffer:,} vs {raw:,} bytes (1/{raw / max(buffer, 1):.0f})"))
    else:
        bars.append(Bar(claim, NOT_MEASURED, "no cnav run with a raw-replay size"))

    for ablation, claim, lower in (("no_kd", "no_kd lowers Avg SR", True), ("no_fr", "no_fr lowers Avg SR", True),
                                   ("uniform", "lof sampling (50 %) >= uniform (50 %) in Avg SR", False)):
        variant = runs.get(("cnav", (ablation,)))
        if not cnav or not variant:
            bars.append(Bar(claim, NOT_MEASURED, f"needs finished cnav and cnav:{ablation} runs"))
            continue
        mine, theirs = mean_or_none([r.avg.sr for r in cnav]), mean_or_none([r.avg.sr for r in variant])
        ok = theirs < mine if lower else mine >= theirs
        bars.append(Bar(claim, MET if ok else NOT_MET, f"cnav {mine:.1f} vs {ablation} {theirs:.1f}"))
    return bars


def format_bars(results: Sequence[RunResults]) -> str:
    """Markdown: one bullet list of bars per arch that has runs."""
    archs = sorted({r.arch for r in results})
    blocks = [f"Quality bars ({arch}):\n" + "\n".join(b.markdown() for b in continual_bars(results, arch))
              for arch in archs]
    return "\n\n".join(blocks)

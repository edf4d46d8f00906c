"""The continual quality bars of issue 6, checked on finished runs: each holds, fails or is undecided by the
95 % interval of the difference it rests on.

Why a module: the README reports every bar with its numbers; computing the verdicts here (and printing them
from `scripts/benchmark_table.py`) keeps those claims produced by the project's code rather than by hand.
The thresholds are the issue's, in one place:

- finetune forgets: its old-category SR after stage 2 is at most `FORGET_FRACTION` of its stage-1 SR;
- cnav's old-category SR at the last stage >= finetune's + `CNAV_MARGIN_POINTS`, and >= replay's;
- cnav's buffer bytes <= raw-replay bytes for the same p times `BUFFER_FRACTION`;
- cnav `no_kd` and `no_fr` each have a lower Avg SR than cnav; cnav (LOF keyframes at 50 %) >= `uniform`.

Each bar is a difference (what the claim says is larger minus the rest, threshold included) with its interval
from `continual.intervals.Bootstrap` (over evaluation episodes, paired between runs on the same episodes, and
over seeds): "holds" when the interval lies above 0, "fails" when below, "undecided" when it contains 0. The
buffer bar is a byte count, not a sample, so it holds or fails outright. Runs are matched per arch by
(method, ablations) in the default stage order. Each verdict also states the SR points of one episode there.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from continual.intervals import (
    FAILS,
    HOLDS,
    NOT_MEASURED,
    UNDECIDED,
    Bootstrap,
    Estimate,
    Statistic,
    avg_statistic,
    format_ci,
    shared_seeds,
    stage_statistic,
)
from continual.results import RunResults

FORGET_FRACTION = 0.5  # "far below": at most half the stage-1 SR
CNAV_MARGIN_POINTS = 15.0
BUFFER_FRACTION = 1 / 50
VERDICTS = (HOLDS, FAILS, UNDECIDED, NOT_MEASURED)


@dataclass(frozen=True)
class Bar:
    claim: str
    status: str  # one of VERDICTS
    numbers: str
    difference: Estimate | None = None
    """the difference the verdict rests on (None for the byte-count bar and bars unmeasured)"""

    def markdown(self) -> str:
        return f"- **{self.claim}: {self.status}**" + (f": {self.numbers}" if self.numbers else "")


def runs_by_entry(results: Sequence[RunResults], arch: str) -> dict[tuple[str, tuple[str, ...]], list[RunResults]]:
    """The runs of `arch` in the default stage order, grouped by (method, ablations): one list of seeds each."""
    entries: dict[tuple[str, tuple[str, ...]], list[RunResults]] = {}
    for run in results:
        if run.avg is None:
            run.finalize()
        if run.arch == arch and list(run.stage_order) == sorted(run.stage_order):
            entries.setdefault((run.method, tuple(run.ablations)), []).append(run)
    return entries


def episode_points(run: RunResults, index: int) -> float:
    """SR points that one episode moves the old-category mean after stage `index`: 100 / (episodes of a
    category x old categories), with the smallest category's episode count."""
    stage = run.stages[index]
    names = [c for c in stage.categories if c not in stage.new_categories]
    episodes = min(stage.per_category[c].episodes for c in names)
    return 100.0 / (max(episodes, 1) * len(names))


def _difference_text(d: Estimate) -> str:
    return f"difference {format_ci(d.value, d.ci)}"


def _seeds(runs: Sequence[RunResults]) -> str:
    seeds = sorted(r.seed for r in runs)
    return f"seed{'s' if len(seeds) > 1 else ''} {', '.join(map(str, seeds))}"


def _compared(a: Sequence[RunResults], b: Sequence[RunResults]) -> str:
    """Which seeds a difference used (`shared_seeds`), and those it left out."""
    seeds_a, seeds_b = {r.seed for r in a}, {r.seed for r in b}
    common = seeds_a & seeds_b
    if not common or seeds_a == seeds_b:
        return f"{_seeds(a)} vs {_seeds(b)}"
    used, left = sorted(common), sorted((seeds_a | seeds_b) - common)
    return (f"on seed{'s' if len(used) > 1 else ''} {', '.join(map(str, used))}, the seeds both have; "
            f"left out: seed{'s' if len(left) > 1 else ''} {', '.join(map(str, left))}")


def paired_difference(boot: Bootstrap, a: Sequence[RunResults], statistic: Statistic, b: Sequence[RunResults],
                      *, margin: float = 0.0) -> Estimate:
    """`boot.difference` of two continual methods on the seeds both have (`continual.intervals.shared_seeds`)."""
    a, b = shared_seeds(a, b)
    return boot.difference(a, statistic, b, margin=margin)


def stage_counts_differ(*groups: Sequence[RunResults]) -> bool:
    """Whether the runs of `groups` have different numbers of stages (their Avg SR would not compare)."""
    return len({len(r.stages) for group in groups for r in group}) > 1


FORGETS_CLAIM = f"finetune forgets (old SR after stage 2 <= {FORGET_FRACTION:g} x stage-1 SR)"


def forgets_bar(finetune: Sequence[RunResults] | None, boot: Bootstrap | None = None) -> Bar:
    """Finetune's old-category SR after stage 2 is at most `FORGET_FRACTION` of its stage-1 SR; its difference
    is FORGET_FRACTION x stage-1 SR minus old SR after stage 2."""
    boot = boot or Bootstrap()
    if not finetune or not all(len(r.stages) >= 2 for r in finetune):
        return Bar(FORGETS_CLAIM, NOT_MEASURED, "no finetune run with two stages")
    first, after = stage_statistic(0), stage_statistic(1, "sr", "old")
    d = boot.estimate(finetune, lambda s, c: FORGET_FRACTION * first(s, c) - after(s, c))
    return Bar(FORGETS_CLAIM, d.verdict(), f"stage-1 SR {boot.point(finetune, first):.1f}, old SR after stage 2 "
               f"{boot.point(finetune, after):.1f}; {_difference_text(d)} ({_seeds(finetune)}; one "
               f"episode = {episode_points(finetune[0], 1):.1f} points)", d)


def old_sr_bar(cnav: Sequence[RunResults] | None, other: Sequence[RunResults] | None, name: str,
               margin: float = 0.0, boot: Bootstrap | None = None) -> Bar:
    """cnav's old-category SR at the last stage >= `other`'s (method `name`) + `margin`."""
    boot = boot or Bootstrap()
    claim = f"cnav old SR at the last stage >= {name}'s" + (f" + {margin:g}" if margin else "")
    last = None if not cnav else len(cnav[0].stages) - 1
    if not cnav or not other or last == 0 or stage_counts_differ(cnav, other):
        return Bar(claim, NOT_MEASURED, f"needs finished cnav and {name} runs")
    old = stage_statistic(last, "sr", "old")
    a, b = shared_seeds(cnav, other)
    d = boot.difference(a, old, b, margin=margin)
    return Bar(claim, d.verdict(), f"{boot.point(a, old):.1f} vs {boot.point(b, old):.1f} after "
               f"stage {last + 1}; {_difference_text(d)} ({_compared(cnav, other)}; one episode "
               f"= {episode_points(cnav[0], last):.1f} points)", d)


def avg_sr_bar(claim: str, larger: Sequence[RunResults] | None, smaller: Sequence[RunResults] | None,
               names: tuple[str, str], boot: Bootstrap | None = None) -> Bar:
    """`larger`'s Avg SR above `smaller`'s (`names` name the two in the numbers and the not-measured note)."""
    boot = boot or Bootstrap()
    if not larger or not smaller:
        return Bar(claim, NOT_MEASURED, f"needs finished {names[0]} and {names[1]} runs")
    if stage_counts_differ(larger, smaller):
        return Bar(claim, NOT_MEASURED, f"{names[0]} and {names[1]} runs have different numbers of stages")
    avg = avg_statistic("sr")
    a, b = shared_seeds(larger, smaller)
    d = boot.difference(a, avg, b)
    return Bar(claim, d.verdict(), f"{names[0]} {boot.point(a, avg):.1f} vs {names[1]} "
               f"{boot.point(b, avg):.1f}; {_difference_text(d)} ({_compared(larger, smaller)})", d)


def continual_bars(results: Sequence[RunResults], arch: str, boot: Bootstrap | None = None) -> list[Bar]:
    """The issue-6 bars for `arch`, each holds / fails / undecided, or unmeasured (a run it needs is missing);
    `boot`: the resampling (default: episodes and seeds, `Bootstrap()`)."""
    runs = runs_by_entry(results, arch)
    finetune, cnav, replay = runs.get(("finetune", ())), runs.get(("cnav", ())), runs.get(("replay", ()))
    boot = boot or Bootstrap()
    bars = [forgets_bar(finetune, boot), old_sr_bar(cnav, finetune, "finetune", CNAV_MARGIN_POINTS, boot),
            old_sr_bar(cnav, replay, "replay", 0.0, boot)]

    claim = f"cnav buffer <= 1/{round(1 / BUFFER_FRACTION)} of raw replay for the same p"
    if cnav and cnav[0].memory.raw_replay_bytes > 0:
        buffer, raw = cnav[0].memory.buffer_bytes, cnav[0].memory.raw_replay_bytes
        bars.append(Bar(claim, HOLDS if buffer <= BUFFER_FRACTION * raw else FAILS,
                        f"{buffer:,} vs {raw:,} bytes (1/{raw / max(buffer, 1):.0f})"))
    else:
        bars.append(Bar(claim, NOT_MEASURED, "no cnav run with a raw-replay size"))

    for ablation, claim in (("no_kd", "no_kd lowers Avg SR"), ("no_fr", "no_fr lowers Avg SR"),
                            ("uniform", "lof sampling (50 %) >= uniform (50 %) in Avg SR")):
        # cnav minus the variant: > 0 is what both kinds of claim say
        bars.append(avg_sr_bar(claim, cnav, runs.get(("cnav", (ablation,))), ("cnav", f"cnav:{ablation}"), boot))
    return bars


def format_bars(results: Sequence[RunResults], boot: Bootstrap | None = None) -> str:
    """Markdown: one bullet list of bars per arch that has runs (`boot` as in `continual_bars`)."""
    archs = sorted({r.arch for r in results})
    blocks = [f"Quality bars ({arch}; difference = claimed larger minus the rest, 95 % interval; holds above 0, "
              "fails below, undecided across):\n" + "\n".join(b.markdown()
                                                             for b in continual_bars(results, arch, boot))
              for arch in archs]
    return "\n\n".join(blocks)

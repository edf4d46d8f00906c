"""The paper's five continual claims, decided on finished runs: holds, fails, undecided or unmeasured.

Why a module: README's claims table (`paper value | ours, mean ± 95 % | verdict`) and
`scripts/benchmark_table.py --json` must say what the project's runs show, computed one way. The claims
(issue 21), each as one or more differences that must be above 0, per arch, on the runs in the default stage
order:

1. finetuning forgets: the quality bar `continual.quality_bars.forgets_bar` (its old-category SR after
   stage 2 at most half its stage-1 SR);
2. C-Nav keeps more old-category SR at the last stage (stage 4) than Data Replay (`quality_bars.old_sr_bar`);
3. Avg SR C-Nav > Data Replay > Merge > LwF ≈ Finetune: cnav − replay, replay − merge, merge − lwf, and
   |lwf − finetune| < `EQUIVALENCE_POINTS` as two one-sided differences (lwf − finetune + 5, finetune − lwf + 5);
4. without KD hurts more than without FR: Avg SR of cnav:no_fr − cnav:no_kd;
5. LOF keyframes at 50 % (cnav's default) ≥ uniform at 50 %: Avg SR of cnav − cnav:uniform
   (`quality_bars.avg_sr_bar`).

A claim's verdict comes from its parts' (`continual.intervals.Estimate.verdict`: the 95 % interval of the
difference above 0, below 0, or across): it **holds** when every part holds, **fails** when one fails, else
it is **undecided**; it is **unmeasured** when a method it needs has no run (never a guess). Its `difference`
is the part that decides it: the failing one, else the undecided one, else the weakest holding one (lowest
lower bound). The paper's values are the HM3D tables of C-NAV (NeurIPS 2025): `PAPER_HM3D_AVG_SR` per arch;
claims 1 and 2 use its old-category SR table, which names no arch.

Each difference is taken on the training seeds both methods have (`continual.intervals.shared_seeds`; its
`seeds` in the JSON, and `ours` names them when a seed of one method is left out), and only between runs with
the same number of stages (else the part is unmeasured). The two one-sided parts of "≈" each need their 95 %
interval above 0, i.e. a 2.5 % level per side: stricter than the usual 90 % intervals of an equivalence test.

Examples:
    >>> from continual.claims import evaluate_claims
    >>> [(c.number, c.verdict) for c in evaluate_claims([], "bev")]
    [(1, 'unmeasured'), (2, 'unmeasured'), (3, 'unmeasured'), (4, 'unmeasured'), (5, 'unmeasured')]
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from continual.intervals import (
    FAILS,
    HOLDS,
    NOT_MEASURED,
    UNDECIDED,
    Bootstrap,
    Estimate,
    Statistic,
    avg_statistic,
    format_pm,
    stage_statistic,
)
from continual.quality_bars import (
    FORGET_FRACTION,
    Bar,
    avg_sr_bar,
    forgets_bar,
    old_sr_bar,
    paired_difference,
    runs_by_entry,
    stage_counts_differ,
)
from continual.results import RunResults

EQUIVALENCE_POINTS = 5.0
""""LwF ≈ Finetune": their Avg SR differ by less than this many SR points (the paper's four archs: 0.3-2.2)"""

PAPER_HM3D_AVG_SR: dict[str, dict[str, float]] = {
    # Table "Performance comparison on the HM3D benchmark" (C-Nav: full feature replay)
    "finetune": {"rnn": 32.8, "transformer": 31.4, "bev": 32.0, "llm": 28.4},
    "lwf": {"rnn": 34.4, "transformer": 31.7, "bev": 32.6, "llm": 26.2},
    "merge": {"rnn": 40.8, "transformer": 45.1, "bev": 45.0, "llm": 42.5},
    "replay": {"rnn": 44.1, "transformer": 52.7, "bev": 53.2, "llm": 52.2},
    "cnav": {"rnn": 50.0, "transformer": 55.8, "bev": 56.3, "llm": 52.2},
    # Table "Ablation studies of dual-path anti-forgetting" (HM3D)
    "cnav:no_kd": {"rnn": 28.2, "transformer": 31.4, "bev": 32.5, "llm": 33.6},
    "cnav:no_fr": {"rnn": 37.9, "transformer": 45.9, "bev": 38.9, "llm": 42.7},
    # Table "Ablation studies of adaptive experience selection" (HM3D), both at 50 % of each trajectory
    "cnav:uniform": {"rnn": 43.2, "transformer": 50.5, "bev": 49.4, "llm": 47.7},
    "cnav:lof": {"rnn": 47.3, "transformer": 53.7, "bev": 52.8, "llm": 51.6},
}
"""the paper's Avg SR (%) per method entry and arch, HM3D; "cnav:lof" is its "Adaptive" row, which is what this
project's default cnav is (LOF keyframes capped at 50 %)"""
PAPER_HM3D_OLD_SR: dict[str, tuple[float, ...]] = {
    # Table "SR on old tasks across stages (HM3D)": stage 1 is the stage-1 SR, later stages the old categories
    "finetune": (69.63, 7.72, 9.83, 9.05),
    "replay": (69.63, 54.60, 48.92, 32.94),
    "cnav": (69.63, 61.38, 52.27, 42.61),
}


@dataclass(frozen=True)
class Part:
    """One difference a claim rests on: `what` (e.g. "cnav − replay"), ours with its interval, the paper's."""

    what: str
    difference: Estimate | None
    paper: float | None = None

    @property
    def verdict(self) -> str:
        return NOT_MEASURED if self.difference is None else self.difference.verdict()

    def to_json(self) -> dict[str, Any]:
        d = self.difference
        return {"what": self.what, "verdict": self.verdict, "difference": None if d is None else round(d.value, 2),
                "interval": None if d is None else d.ci, "paper_difference": self.paper,
                "seeds": None if d is None or d.seeds is None else list(d.seeds)}


@dataclass(frozen=True)
class Claim:
    """A claim of the paper on one arch's runs: its verdict, the parts behind it and the numbers shown."""

    number: int
    claim: str
    arch: str | None
    methods: tuple[str, ...]
    """the method entries it needs ("cnav", "cnav:no_kd", ...)"""
    present: tuple[str, ...]
    parts: tuple[Part, ...]
    paper: str
    """the paper's numbers, as README shows them ("-" where the paper has none for the arch)"""
    ours: str
    """our numbers, mean ± 95 % (or why the claim is unmeasured)"""
    quantities: dict[str, Estimate] = field(default_factory=dict)

    @property
    def missing(self) -> tuple[str, ...]:
        return tuple(m for m in self.methods if m not in self.present)

    @property
    def verdict(self) -> str:
        verdicts = [p.verdict for p in self.parts]
        if self.missing or NOT_MEASURED in verdicts:
            return NOT_MEASURED
        if FAILS in verdicts:
            return FAILS
        return UNDECIDED if UNDECIDED in verdicts else HOLDS

    @property
    def deciding(self) -> Part | None:
        """The part the verdict rests on (see the module docstring); None when a part is unmeasured."""
        if self.verdict == NOT_MEASURED:
            return None
        ranked = sorted(self.parts, key=lambda p: ({FAILS: 0, UNDECIDED: 1, HOLDS: 2}[p.verdict],
                                                   p.difference.high if p.verdict == FAILS else p.difference.low))
        return ranked[0]

    def to_json(self) -> dict[str, Any]:
        part = self.deciding
        paper_parts = [p.paper for p in self.parts if p.paper is not None]
        if part is not None:
            paper_difference = part.paper
        else:
            paper_difference = min(paper_parts) if len(paper_parts) == len(self.parts) else None
        return {"number": self.number, "claim": self.claim, "arch": self.arch, "methods": list(self.methods),
                "present": list(self.present), "missing": list(self.missing), "verdict": self.verdict,
                "part": None if part is None else part.what,
                "difference": None if part is None else round(part.difference.value, 2),
                "interval": None if part is None else part.difference.ci,
                "seeds": None if part is None or part.difference.seeds is None else list(part.difference.seeds),
                "paper": self.paper, "paper_difference": paper_difference, "ours": self.ours,
                "quantities": {k: {"mean": round(e.value, 2), "interval": e.ci} for k, e in self.quantities.items()},
                "parts": [p.to_json() for p in self.parts]}


CLAIMS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("finetuning forgets", ("finetune",)),
    ("C-Nav keeps more old-category SR at the last stage than Data Replay", ("cnav", "replay")),
    ("Avg SR: C-Nav > Data Replay > Merge > LwF ≈ Finetune", ("cnav", "replay", "merge", "lwf", "finetune")),
    ("without KD hurts more than without FR (Avg SR)", ("cnav:no_kd", "cnav:no_fr")),
    ("LOF keyframes at 50 % ≥ uniform at 50 % (Avg SR)", ("cnav", "cnav:uniform")),
)
"""(claim, the method entries it needs), in the issue's order"""


def entry_name(method: str, ablations: Sequence[str]) -> str:
    """"cnav", "cnav:no_kd", "cnav:no_kd,uniform": the grid's spelling (`continual.benchmark.parse_method`)."""
    return method + (":" + ",".join(ablations) if ablations else "")


def _paper(entry: str, arch: str | None) -> float | None:
    """The paper's Avg SR of `entry` on `arch`; for arch None the mean over its four archs."""
    values = PAPER_HM3D_AVG_SR.get(entry, {})
    if arch is None:
        return round(sum(values.values()) / len(values), 2) if values else None
    return values.get(arch)


def _sub(a: float | None, b: float | None, margin: float = 0.0) -> float | None:
    return None if a is None or b is None else round(a - b - margin, 2)


def _text(estimates: dict[str, Estimate], part: Part | None = None) -> str:
    shown = [f"{name} {format_pm(e.value, e.ci)}" for name, e in estimates.items()]
    if part is not None and part.difference is not None:
        d = part.difference
        on = f" (seed{'s' if len(d.seeds) > 1 else ''} {', '.join(map(str, d.seeds))})" if d.seeds else ""
        shown.append(f"{part.what}: {format_pm(d.value, d.ci)}{on}")
    return "; ".join(shown)


def _from_bar(bar: Bar, what: str, paper: float | None) -> Part:
    return Part(what, None if bar.status == NOT_MEASURED else bar.difference, paper)


def evaluate_claims(results: Sequence[RunResults], arch: str | None, *, split: str = "hm3d",
                    boot: Bootstrap | None = None) -> list[Claim]:
    """The five claims on `results` of `arch` (None: no runs at all, every claim unmeasured). Paper values are
    the HM3D tables' for `arch` (for None the mean over the paper's four archs; none for another split)."""
    boot = boot or Bootstrap()
    runs = {entry_name(m, a): r for (m, a), r in runs_by_entry(results, arch).items()} if arch else {}
    hm3d = split == "hm3d"
    avg = avg_statistic("sr")

    def paper_avg(entry: str) -> float | None:
        return _paper(entry, arch) if hm3d else None

    def estimates(named: dict[str, tuple[str, Statistic]]) -> dict[str, Estimate]:
        """{label: estimate} of the entries that have runs, from {label: (entry, statistic)}."""
        return {label: boot.estimate(runs[entry], statistic) for label, (entry, statistic) in named.items()
                if entry in runs}

    def claim(number: int, parts: Sequence[Part], paper: str, quantities: dict[str, Estimate]) -> Claim:
        text, methods = CLAIMS[number - 1]
        present = tuple(m for m in methods if m in runs)
        missing = [m for m in methods if m not in runs]
        made = Claim(number, text, arch, methods, present, tuple(parts), paper, "", quantities)
        if missing:
            ours = f"no runs of {', '.join(missing)}" + (f"; {_text(quantities)}" if quantities else "")
        elif made.verdict == NOT_MEASURED:
            ours = "; ".join(p.what + " has no interval" for p in parts if p.verdict == NOT_MEASURED)
        else:
            ours = _text(quantities, made.deciding)
        return Claim(number, text, arch, methods, present, tuple(parts), paper, ours, quantities)

    out = []
    # 1. finetuning forgets
    old_paper = PAPER_HM3D_OLD_SR if hm3d else {}
    ft = old_paper.get("finetune")
    bar = forgets_bar(runs.get("finetune"), boot)
    quantities = {}
    if "finetune" in runs and all(len(r.stages) >= 2 for r in runs["finetune"]):
        quantities = estimates({"stage-1 SR": ("finetune", stage_statistic(0)),
                                  "old SR after stage 2": ("finetune", stage_statistic(1, "sr", "old"))})
    out.append(claim(1, [_from_bar(bar, f"{FORGET_FRACTION:g} × stage-1 SR − old SR after stage 2",
                                   None if ft is None else round(FORGET_FRACTION * ft[0] - ft[1], 2))],
                     "-" if ft is None else f"Finetuning: old SR {ft[0]:.1f} → {ft[1]:.1f} after stage 2", quantities))

    # 2. cnav keeps more old SR at the last stage than replay
    cnav_old, replay_old = old_paper.get("cnav"), old_paper.get("replay")
    bar = old_sr_bar(runs.get("cnav"), runs.get("replay"), "replay", 0.0, boot)
    quantities = {}
    if bar.status != NOT_MEASURED:
        last = len(runs["cnav"][0].stages) - 1
        old = stage_statistic(last, "sr", "old")
        quantities = estimates({f"cnav old SR at stage {last + 1}": ("cnav", old),
                                  f"replay old SR at stage {last + 1}": ("replay", old)})
    paper = "-" if cnav_old is None else f"old SR at stage 4: C-Nav {cnav_old[-1]:.1f} vs DP {replay_old[-1]:.1f}"
    out.append(claim(2, [_from_bar(bar, "cnav − replay (old SR, last stage)",
                                   None if cnav_old is None else _sub(cnav_old[-1], replay_old[-1]))],
                     paper, quantities))

    # 3. the Avg SR order
    chain = ("cnav", "replay", "merge", "lwf", "finetune")

    def comparable(a: str, b: str) -> bool:
        return a in runs and b in runs and not stage_counts_differ(runs[a], runs[b])

    parts = []
    for larger, smaller in zip(chain[:3], chain[1:4], strict=True):
        both = comparable(larger, smaller)
        parts.append(Part(f"{larger} − {smaller}", paired_difference(boot, runs[larger], avg, runs[smaller]) if both
                          else None, _sub(paper_avg(larger), paper_avg(smaller))))
    for a, b in (("lwf", "finetune"), ("finetune", "lwf")):
        both = comparable(a, b)
        parts.append(Part(f"{a} − {b} + {EQUIVALENCE_POINTS:g}",
                          paired_difference(boot, runs[a], avg, runs[b], margin=-EQUIVALENCE_POINTS) if both
                          else None,
                          _sub(paper_avg(a), paper_avg(b), -EQUIVALENCE_POINTS)))
    values = [paper_avg(m) for m in chain]
    shown = [f"{name} {v:.1f}" for name, v in zip(("C-Nav", "DP", "Merge", "LwF", "Finetuning"), values, strict=True)
             if v is not None]
    paper = "-" if None in values else " > ".join(shown[:4]) + f" ≈ {shown[4]}"
    out.append(claim(3, parts, paper, estimates({f"{m} Avg SR": (m, avg) for m in chain})))

    # 4. no_kd hurts more than no_fr
    bar = avg_sr_bar("no_fr above no_kd", runs.get("cnav:no_fr"), runs.get("cnav:no_kd"),
                     ("cnav:no_fr", "cnav:no_kd"), boot)
    no_fr, no_kd = paper_avg("cnav:no_fr"), paper_avg("cnav:no_kd")
    out.append(claim(4, [_from_bar(bar, "cnav:no_fr − cnav:no_kd", _sub(no_fr, no_kd))],
                     "-" if no_fr is None else f"w/o FR {no_fr:.1f} vs w/o KD {no_kd:.1f}",
                     estimates({f"{m} Avg SR": (m, avg) for m in ("cnav:no_fr", "cnav:no_kd")})))

    # 5. lof >= uniform
    bar = avg_sr_bar("lof above uniform", runs.get("cnav"), runs.get("cnav:uniform"), ("cnav", "cnav:uniform"), boot)
    lof, uniform = paper_avg("cnav:lof"), paper_avg("cnav:uniform")
    out.append(claim(5, [_from_bar(bar, "cnav − cnav:uniform", _sub(lof, uniform))],
                     "-" if lof is None else f"LOF {lof:.1f} vs uniform {uniform:.1f}",
                     estimates({f"{m} Avg SR": (m, avg) for m in ("cnav", "cnav:uniform")})))
    return out

"""The results contract of a continual run: `runs/<run>/results.json`, its typed records and their checks.

Why here: the stage runner writes this file and every benchmark, report and check reads it, so its shape,
the derived metrics (Avg, Last, forgetting, the stage x category SR matrix) and its validation live in one
module. SR, SPL and soft SPL are percentages in [0, 100]; a stage's SR / SPL is the mean over its seen
categories (the paper averages per category, not per episode).

Shape (`stages[k]` is the k-th stage learned, `stages[k].stage == stage_order[k]` the split stage it learned,
so `new_categories` are that split stage's categories; positions in the sequence are list indices)::

    {"arch", "method", "split", "preset", "seed", "ablations": [...], "stage_order": [...],
     "hyperparameters": {...},
     "stages": [{"stage", "categories", "new_categories", "sr", "spl", "sr_new", "sr_old",
                 "sr_ci95", "spl_ci95", "sr_new_ci95", "sr_old_ci95",
                 "per_category": {cat: {"sr", "spl", "episodes"[, "soft_spl"], "sr_ci95", "spl_ci95"
                                        [, "per_episode": {"episode_id": [...], "success": [0 | 1, ...],
                                                           "spl": [0..1, ...]}]}},
                 "train_seconds"[, "soft_spl"],
                 ...further keys of the runner (train_steps, train_loss) are kept as they are}],
     "avg": {"sr", "spl", "sr_ci95", "spl_ci95"}, "last": {...the same}, "forgetting",
     "memory": {"buffer_bytes", "raw_replay_bytes"[, "model_bytes"]},
     "sr_matrix": {"stages": [...], "categories": [...], "sr": [[sr | null, ...], ...]},
     "intervals": {how the *_ci95 were computed}}

Every `*_ci95` is a 95 % interval [low, high] in percent, or null where it cannot be computed (`sr_old_ci95`
at the first stage; SPL intervals of results written before per-episode records were kept): Wilson for one
category after one stage, a seeded bootstrap over episodes for the rest (`continual.intervals`). They are
derived, so `finalize()` recomputes them; documents without them (older runs) still load.

Examples:
    >>> from continual.results import RunResults, StageResult
    >>> s1 = StageResult.from_eval(1, ["bed", "chair"], ["bed", "chair"],
    ...                            {"bed": {"sr": 60.0, "spl": 30.0, "episodes": 5},
    ...                             "chair": {"sr": 40.0, "spl": 20.0, "episodes": 5}}, train_seconds=12.0)
    >>> s2 = StageResult.from_eval(2, ["bed", "chair", "sofa"], ["sofa"],
    ...                            {"bed": {"sr": 20.0, "spl": 10.0, "episodes": 5},
    ...                             "chair": {"sr": 40.0, "spl": 20.0, "episodes": 5},
    ...                             "sofa": {"sr": 90.0, "spl": 45.0, "episodes": 5}}, train_seconds=10.0)
    >>> run = RunResults(arch="rnn", method="finetune", split="hm3d", preset="tiny", seed=0,
    ...                  stages=[s1, s2]).finalize()
    >>> run.avg.sr, run.last.sr, run.forgetting, s2.sr_old, s2.sr_new
    (50.0, 50.0, 20.0, 30.0, 90.0)
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

from cnav_sapien.fileio import atomic_write_text
from continual import intervals

RESULTS_FILE = "results.json"
STAGE_CI_KEYS = ("sr_ci95", "spl_ci95", "sr_new_ci95", "sr_old_ci95")
_STAGE_KEYS = ("stage", "categories", "new_categories", "sr", "spl", "sr_new", "sr_old", "per_category",
               "train_seconds", "soft_spl", *STAGE_CI_KEYS)
TOLERANCE = 0.05
"""how far a stored derived value (stage SR, Avg, ...) may be from its recomputation (rounded inputs)"""


class ResultsError(ValueError):
    """A results.json (or the records built for it) that breaks the contract; the message names the key."""


def mean_or_none(values: Sequence[float]) -> float | None:
    """The arithmetic mean; None for no values (a stage without old categories, a run without stages)."""
    return sum(values) / len(values) if values else None


@dataclass
class EpisodeOutcomes:
    """Per-episode results of one category after one stage, in evaluation order: episode ids, success (0 / 1)
    and SPL as the env reports it (a fraction in [0, 1]). Why kept: the intervals resample episodes, and
    runs evaluated on the same episodes (every seed and method of a preset) are compared episode by episode."""

    episode_id: list[str]
    success: list[bool]
    spl: list[float]

    @classmethod
    def coerce(cls, value: EpisodeOutcomes | Mapping[str, Any]) -> EpisodeOutcomes:
        if isinstance(value, EpisodeOutcomes):
            return value
        return cls(episode_id=[str(e) for e in value["episode_id"]], success=[bool(s) for s in value["success"]],
                   spl=[float(v) for v in value["spl"]])

    @classmethod
    def from_records(cls, records: Sequence[Any]) -> EpisodeOutcomes:
        """From evaluation records (`agents.evaluation.EpisodeRecord`s or their JSON dicts)."""
        def get(record: Any, key: str) -> Any:
            return record[key] if isinstance(record, Mapping) else getattr(record, key)
        return cls(episode_id=[str(get(r, "episode_id")) for r in records],
                   success=[bool(get(r, "success")) for r in records], spl=[float(get(r, "spl")) for r in records])

    def to_json(self) -> dict[str, list]:
        return {"episode_id": list(self.episode_id), "success": [int(s) for s in self.success],
                "spl": [round(v, 4) for v in self.spl]}


@dataclass
class CategoryResult:
    """Evaluation of one goal category after one stage: SR / SPL (percent) over `episodes` episodes, with their
    95 % intervals (`sr_ci95` Wilson, `spl_ci95` bootstrap; derived) and, when kept, the per-episode results."""

    sr: float
    spl: float
    episodes: int
    soft_spl: float | None = None
    per_episode: EpisodeOutcomes | None = None
    sr_ci95: list[float] | None = None
    spl_ci95: list[float] | None = None

    @classmethod
    def coerce(cls, value: CategoryResult | Mapping[str, Any]) -> CategoryResult:
        if isinstance(value, CategoryResult):
            return value
        missing = [key for key in ("sr", "spl", "episodes") if key not in value]
        if missing:
            raise ResultsError(f"category result {dict(value)!r} is missing {', '.join(missing)}")
        return cls(sr=float(value["sr"]), spl=float(value["spl"]), episodes=int(value["episodes"]),
                   soft_spl=None if value.get("soft_spl") is None else float(value["soft_spl"]),
                   per_episode=None if value.get("per_episode") is None else EpisodeOutcomes.coerce(
                       value["per_episode"]),
                   sr_ci95=intervals.ci_or_none(value.get("sr_ci95")),
                   spl_ci95=intervals.ci_or_none(value.get("spl_ci95")))

    def annotate(self, category: str, bootstrap: intervals.Bootstrap | None = None) -> CategoryResult:
        """Compute `sr_ci95` and `spl_ci95`; returns self."""
        self.sr_ci95, self.spl_ci95 = intervals.category_intervals(self, category, bootstrap)
        return self

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"sr": self.sr, "spl": self.spl, "episodes": self.episodes}
        if self.soft_spl is not None:
            out["soft_spl"] = self.soft_spl
        out["sr_ci95"], out["spl_ci95"] = self.sr_ci95, self.spl_ci95
        if self.per_episode is not None:
            out["per_episode"] = self.per_episode.to_json()
        return out


@dataclass
class Metrics:
    """An SR / SPL pair in percent (the paper's Avg and Last columns), with 95 % bootstrap intervals."""

    sr: float
    spl: float
    sr_ci95: list[float] | None = None
    spl_ci95: list[float] | None = None

    @classmethod
    def coerce(cls, value: Mapping[str, Any]) -> Metrics:
        return cls(sr=float(value["sr"]), spl=float(value["spl"]), sr_ci95=intervals.ci_or_none(value.get("sr_ci95")),
                   spl_ci95=intervals.ci_or_none(value.get("spl_ci95")))

    def to_json(self) -> dict[str, Any]:
        return {"sr": self.sr, "spl": self.spl, "sr_ci95": self.sr_ci95, "spl_ci95": self.spl_ci95}


@dataclass
class Memory:
    """Bytes a method keeps between stages: its feature buffer and / or its raw replay trajectories."""

    buffer_bytes: int = 0
    raw_replay_bytes: int = 0
    model_bytes: int | None = None
    """previous-stage model copies a method keeps (LwF teacher, merge anchor), when the runner reports it"""

    @classmethod
    def coerce(cls, value: Memory | Mapping[str, Any]) -> Memory:
        if isinstance(value, Memory):
            return value
        return cls(buffer_bytes=int(value["buffer_bytes"]), raw_replay_bytes=int(value["raw_replay_bytes"]),
                   model_bytes=None if value.get("model_bytes") is None else int(value["model_bytes"]))

    def to_json(self) -> dict[str, int]:
        out = {"buffer_bytes": self.buffer_bytes, "raw_replay_bytes": self.raw_replay_bytes}
        if self.model_bytes is not None:
            out["model_bytes"] = self.model_bytes
        return out


@dataclass
class SRMatrix:
    """SR of every category (columns, in order of first appearance) after every stage (rows, in learning
    order; `stages` are their split stages); None where a category is not yet seen."""

    stages: list[int]
    categories: list[str]
    sr: list[list[float | None]]

    def to_json(self) -> dict[str, Any]:
        return {"stages": list(self.stages), "categories": list(self.categories), "sr": [list(r) for r in self.sr]}


@dataclass
class StageResult:
    """Evaluation after training split stage `stage` (1-based) on all categories seen so far; `extra` holds
    further keys the runner records per stage (train steps, final loss), written back unchanged."""

    stage: int
    categories: list[str]
    new_categories: list[str]
    sr: float
    spl: float
    sr_new: float
    sr_old: float | None
    per_category: dict[str, CategoryResult]
    train_seconds: float
    soft_spl: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    sr_ci95: list[float] | None = None
    spl_ci95: list[float] | None = None
    sr_new_ci95: list[float] | None = None
    sr_old_ci95: list[float] | None = None

    @classmethod
    def from_eval(cls, stage: int, categories_seen: Sequence[str], new_categories: Sequence[str],
                  per_category: Mapping[str, CategoryResult | Mapping[str, Any]],
                  train_seconds: float) -> StageResult:
        """The stage record from per-category evaluation results (SR / SPL in percent).

        `sr` / `spl` are means over `categories_seen`, `sr_new` over `new_categories`, `sr_old` over the
        previously seen categories (None when there are none, i.e. at stage 1); `soft_spl` is the mean when
        every category reports one. A category result may carry `per_episode` records
        (`EpisodeOutcomes`); the 95 % intervals are computed here (`annotate`).
        """
        categories = list(categories_seen)
        new = list(new_categories)
        per_cat = {name: CategoryResult.coerce(value) for name, value in per_category.items()}
        missing = [c for c in categories if c not in per_cat]
        if missing:
            raise ResultsError(f"stage {stage}: per_category has no result for {', '.join(missing)} "
                               f"(seen categories: {', '.join(categories)})")
        extra = [c for c in per_cat if c not in categories]
        if extra:
            raise ResultsError(f"stage {stage}: per_category has unseen categories {', '.join(extra)} "
                               f"(seen categories: {', '.join(categories)})")
        stray = [c for c in new if c not in categories]
        if stray or not new:
            raise ResultsError(f"stage {stage}: new_categories {new} must be a non-empty subset of the seen "
                               f"categories {categories}")
        old = [c for c in categories if c not in new]
        soft = [per_cat[c].soft_spl for c in categories]
        return cls(stage=stage, categories=categories, new_categories=new,
                   sr=mean_or_none([per_cat[c].sr for c in categories]),
                   spl=mean_or_none([per_cat[c].spl for c in categories]),
                   sr_new=mean_or_none([per_cat[c].sr for c in new]),
                   sr_old=mean_or_none([per_cat[c].sr for c in old]),
                   per_category={c: per_cat[c] for c in categories}, train_seconds=float(train_seconds),
                   soft_spl=None if any(s is None for s in soft) else mean_or_none(soft)).annotate()

    def annotate(self, bootstrap: intervals.Bootstrap | None = None, token: str | None = None,
                 stages: Sequence[StageResult] | None = None) -> StageResult:
        """Compute the 95 % intervals of the stage and of each category; returns self. `token` (the run's
        `intervals.run_token`) and `stages` (the run's stages, this one among them) let cells without
        per-episode records be resampled, drawn apart per run and stage (else those intervals stay None)."""
        bootstrap = bootstrap or intervals.Bootstrap()
        stages = list(stages) if stages is not None else [self]
        for category, result in self.per_category.items():
            result.annotate(category, bootstrap)
        index = next(i for i, s in enumerate(stages) if s is self)
        for key, value in intervals.stage_intervals(stages, index, bootstrap, token).items():
            setattr(self, key, value)
        return self

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "stage": self.stage, "categories": list(self.categories), "new_categories": list(self.new_categories),
            "sr": self.sr, "spl": self.spl, "sr_new": self.sr_new, "sr_old": self.sr_old,
            "per_category": {c: r.to_json() for c, r in self.per_category.items()},
            "train_seconds": self.train_seconds,
        }
        if self.soft_spl is not None:
            out["soft_spl"] = self.soft_spl
        out.update({key: getattr(self, key) for key in STAGE_CI_KEYS})
        return {**self.extra, **out}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> StageResult:
        return cls(stage=int(d["stage"]), categories=list(d["categories"]), new_categories=list(d["new_categories"]),
                   sr=float(d["sr"]), spl=float(d["spl"]), sr_new=float(d["sr_new"]),
                   sr_old=None if d["sr_old"] is None else float(d["sr_old"]),
                   per_category={c: CategoryResult.coerce(v) for c, v in d["per_category"].items()},
                   train_seconds=float(d["train_seconds"]),
                   soft_spl=None if d.get("soft_spl") is None else float(d["soft_spl"]),
                   extra={k: v for k, v in d.items() if k not in _STAGE_KEYS},
                   **{key: intervals.ci_or_none(d.get(key)) for key in STAGE_CI_KEYS})


@dataclass
class RunResults:
    """One continual run (arch x method x split x preset x seed): its stages and the metrics derived from them.

    `avg`, `last`, `forgetting` and `sr_matrix` are derived: `finalize()` computes them from `stages`.
    `stage_order` defaults to the stages' own split stages; `memory` may be given as a dict;
    `hyperparameters` is whatever JSON-serialisable dict the runner logs with the results.
    """

    arch: str
    method: str
    split: str
    preset: str
    seed: int
    stages: list[StageResult]
    ablations: list[str] = field(default_factory=list)
    stage_order: list[int] = field(default_factory=list)
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    memory: Memory = field(default_factory=Memory)
    avg: Metrics | None = None
    last: Metrics | None = None
    forgetting: float | None = None
    sr_matrix: SRMatrix | None = None

    def __post_init__(self) -> None:
        self.memory = Memory.coerce(self.memory)
        self.ablations = list(self.ablations)
        self.stage_order = list(self.stage_order)

    @property
    def label(self) -> str:
        """`method` with its ablations, e.g. "cnav" or "cnav+no_kd" (one row of a benchmark table)."""
        return "+".join([self.method, *self.ablations])

    def finalize(self) -> RunResults:
        """Compute avg (mean of stage SR / SPL), last (final stage), forgetting, sr_matrix and every 95 %
        interval (`continual.intervals`: over this run's episodes); returns self.

        Forgetting: for each category seen before the last stage, its best SR at an earlier stage minus its
        SR at the last stage, averaged over those categories (None with a single stage).
        """
        if not self.stages:
            raise ResultsError("results: stages must be a non-empty list of stage results")
        if not self.stage_order:
            self.stage_order = [s.stage for s in self.stages]
        bootstrap, token = intervals.Bootstrap(), intervals.run_token(self)
        for stage in self.stages:
            stage.annotate(bootstrap, token, self.stages)

        def metrics(statistic: Any) -> Metrics:
            sr = bootstrap.stage_estimate(self.stages, statistic("sr"), token)
            spl = bootstrap.stage_estimate(self.stages, statistic("spl"), token)
            return Metrics(sr=sr.value, spl=spl.value, sr_ci95=sr.ci, spl_ci95=spl.ci)
        self.avg = metrics(intervals.avg_statistic)
        self.last = metrics(intervals.last_statistic)
        final = self.stages[-1]
        drops = []
        for category in final.categories:
            earlier = [s.per_category[category].sr for s in self.stages[:-1] if category in s.per_category]
            if earlier:
                drops.append(max(earlier) - final.per_category[category].sr)
        self.forgetting = mean_or_none(drops)
        columns = list(dict.fromkeys(c for s in self.stages for c in s.categories))
        self.sr_matrix = SRMatrix(
            stages=[s.stage for s in self.stages], categories=columns,
            sr=[[s.per_category[c].sr if c in s.per_category else None for c in columns] for s in self.stages])
        return self

    def to_json(self) -> dict[str, Any]:
        """The results.json document (derived metrics computed first)."""
        self.finalize()
        return {
            "arch": self.arch, "method": self.method, "split": self.split, "preset": self.preset, "seed": self.seed,
            "ablations": list(self.ablations), "stage_order": list(self.stage_order),
            "hyperparameters": dict(self.hyperparameters),
            "stages": [s.to_json() for s in self.stages],
            "avg": self.avg.to_json(), "last": self.last.to_json(), "forgetting": self.forgetting,
            "memory": self.memory.to_json(), "sr_matrix": self.sr_matrix.to_json(),
            "intervals": dict(intervals.interval_method()),
        }

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> RunResults:
        """Records from a results.json document, validated (`ResultsError` on the first bad key)."""
        validate_results(d)
        return _from_json(d)


def _from_json(d: Mapping[str, Any]) -> RunResults:
    matrix = d["sr_matrix"]
    return RunResults(
        arch=d["arch"], method=d["method"], split=d["split"], preset=d["preset"], seed=int(d["seed"]),
        stages=[StageResult.from_json(s) for s in d["stages"]], ablations=list(d["ablations"]),
        stage_order=[int(k) for k in d["stage_order"]], hyperparameters=dict(d["hyperparameters"]),
        memory=Memory.coerce(d["memory"]),
        avg=Metrics.coerce(d["avg"]), last=Metrics.coerce(d["last"]),
        forgetting=None if d["forgetting"] is None else float(d["forgetting"]),
        sr_matrix=SRMatrix(stages=[int(k) for k in matrix["stages"]], categories=list(matrix["categories"]),
                           sr=[[None if v is None else float(v) for v in row] for row in matrix["sr"]]))


# ---- validation ----------------------------------------------------------------------------------------
def _fail(key: str, problem: str) -> NoReturn:
    raise ResultsError(f"results: {key} {problem}")


def _get(d: Any, key: str, where: str) -> Any:
    if not isinstance(d, Mapping):
        _fail(where or "document", f"must be an object, got {type(d).__name__}")
    path = f"{where}.{key}" if where else key
    if key not in d:
        _fail(path, "is missing")
    return d[key]


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _percent(d: Any, key: str, where: str, *, nullable: bool = False) -> float | None:
    v = _get(d, key, where)
    path = f"{where}.{key}" if where else key
    if v is None and nullable:
        return None
    if not _is_number(v) or not 0.0 <= v <= 100.0:
        _fail(path, f"must be a percentage in [0, 100]{' or null' if nullable else ''}, got {v!r}")
    return float(v)


def _typed(d: Any, key: str, where: str, kind: type | tuple[type, ...], desc: str) -> Any:
    v = _get(d, key, where)
    if not isinstance(v, kind) or isinstance(v, bool):
        _fail(f"{where}.{key}" if where else key, f"must be {desc}, got {v!r}")
    return v


def _strings(d: Any, key: str, where: str) -> list[str]:
    v = _typed(d, key, where, list, "a list of strings")
    if not all(isinstance(x, str) for x in v):
        _fail(f"{where}.{key}" if where else key, f"must be a list of strings, got {v!r}")
    return v


def _close(stored: float | None, computed: float | None, path: str) -> None:
    if (stored is None) != (computed is None) or (
            stored is not None and abs(stored - computed) > TOLERANCE):
        shown = "null" if computed is None else f"{computed:.4g}"
        _fail(path, f"= {stored!r} disagrees with its recomputation from the stages ({shown})")


def _check_ci(d: Mapping[str, Any], key: str, where: str) -> None:
    problem = intervals.check_ci(d.get(key))
    if problem:
        _fail(f"{where}.{key}", problem)


def _validate_per_episode(result: Mapping[str, Any], where: str) -> None:
    """Optional per-episode records: three lists as long as `episodes`, agreeing with the cell's SR / SPL."""
    records = result.get("per_episode")
    if records is None:
        return
    where = f"{where}.per_episode"
    ids = _strings(records, "episode_id", where)
    success = _typed(records, "success", where, list, "a list of 0 / 1")
    spl = _typed(records, "spl", where, list, "a list of numbers in [0, 1]")
    if not len(ids) == len(success) == len(spl) == result["episodes"]:
        _fail(where, f"must hold {result['episodes']} episodes (the cell's count) in each list, got "
                     f"{len(ids)} ids, {len(success)} successes, {len(spl)} SPL values")
    if len(set(ids)) != len(ids):
        _fail(f"{where}.episode_id", "must not repeat an episode")
    if not all(v in (0, 1) for v in success):
        _fail(f"{where}.success", f"must be a list of 0 / 1, got {success!r}")
    if not all(_is_number(v) and 0.0 <= v <= 1.0 for v in spl):
        _fail(f"{where}.spl", "must be a list of numbers in [0, 1]")
    if ids:
        _close(result["sr"], 100.0 * sum(success) / len(ids), f"{where[:-len('.per_episode')]}.sr")
        _close(result["spl"], 100.0 * sum(spl) / len(ids), f"{where[:-len('.per_episode')]}.spl")


def _validate_stage(s: Any, where: str) -> None:
    stage = _typed(s, "stage", where, int, "an integer >= 1")
    if stage < 1:
        _fail(f"{where}.stage", f"must be an integer >= 1, got {stage!r}")
    categories = _strings(s, "categories", where)
    new = _strings(s, "new_categories", where)
    for key in ("sr", "spl", "sr_new"):
        _percent(s, key, where)
    _percent(s, "sr_old", where, nullable=True)
    per_category = _typed(s, "per_category", where, dict, "an object {category: {sr, spl, episodes}}")
    for category in categories:
        cat_where = f"{where}.per_category.{category}"
        if category not in per_category:
            _fail(cat_where, "is missing (every seen category needs a result)")
        _percent(per_category[category], "sr", cat_where)
        _percent(per_category[category], "spl", cat_where)
        episodes = _typed(per_category[category], "episodes", cat_where, int, "an integer >= 0")
        if episodes < 0:
            _fail(f"{cat_where}.episodes", f"must be an integer >= 0, got {episodes!r}")
        if per_category[category].get("soft_spl") is not None:
            _percent(per_category[category], "soft_spl", cat_where)
        for key in ("sr_ci95", "spl_ci95"):
            _check_ci(per_category[category], key, cat_where)
        _validate_per_episode(per_category[category], cat_where)
    for category in per_category:
        if category not in categories:
            _fail(f"{where}.per_category.{category}", f"is not a seen category ({', '.join(categories)})")
    for category in new:
        if category not in categories:
            _fail(f"{where}.new_categories", f"has {category!r}, which is not in categories")
    if not new:
        _fail(f"{where}.new_categories", "must not be empty")
    if s.get("soft_spl") is not None:
        _percent(s, "soft_spl", where)
    for key in STAGE_CI_KEYS:
        _check_ci(s, key, where)
    seconds = _get(s, "train_seconds", where)
    if not _is_number(seconds) or seconds < 0:
        _fail(f"{where}.train_seconds", f"must be a number >= 0, got {seconds!r}")


def validate_results(results: Mapping[str, Any]) -> None:
    """Check a results.json document against the contract; `ResultsError` names the first bad or missing key.

    Beyond keys and types it checks that SR / SPL are percentages, that stages are numbered 1, 2, ... with
    growing category sets, and that the derived values (stage means, sr_new / sr_old, avg, last, forgetting,
    sr_matrix) agree with their recomputation from per_category within `TOLERANCE`.
    """
    for key in ("arch", "method", "split", "preset"):
        v = _get(results, key, "")
        if not isinstance(v, str) or not v:
            _fail(key, f"must be a non-empty string, got {v!r}")
    _typed(results, "seed", "", int, "an integer")
    _strings(results, "ablations", "")
    order = _typed(results, "stage_order", "", list, "a list of stage numbers")
    if not all(isinstance(k, int) and not isinstance(k, bool) and k >= 1 for k in order) or \
            len(set(order)) != len(order):
        _fail("stage_order", f"must be a list of distinct stage numbers >= 1, got {order!r}")
    _typed(results, "hyperparameters", "", dict, "an object")
    stages = _typed(results, "stages", "", list, "a non-empty list of stage results")
    if not stages:
        _fail("stages", "must be a non-empty list of stage results")
    for i, s in enumerate(stages):
        _validate_stage(s, f"stages[{i}]")
        if i < len(order) and s["stage"] != order[i]:
            _fail(f"stages[{i}].stage", f"must be stage_order[{i}] = {order[i]}, got {s['stage']}")
        if i and not set(stages[i - 1]["categories"]) <= set(s["categories"]):
            _fail(f"stages[{i}].categories", "must contain every category seen at the stage before")
    if len(order) != len(stages):
        _fail("stage_order", f"must have one entry per stage ({len(stages)}), got {order!r}")
    for key in ("avg", "last"):
        _percent(_get(results, key, ""), "sr", key)
        _percent(_get(results, key, ""), "spl", key)
        _check_ci(results[key], "sr_ci95", key)
        _check_ci(results[key], "spl_ci95", key)
    forgetting = _get(results, "forgetting", "")
    if forgetting is not None and (not _is_number(forgetting) or abs(forgetting) > 100):
        _fail("forgetting", f"must be a number in [-100, 100] or null, got {forgetting!r}")
    memory = _get(results, "memory", "")
    for key in ("buffer_bytes", "raw_replay_bytes", "model_bytes"):
        if key == "model_bytes" and memory.get(key) is None:
            continue
        v = _typed(memory, key, "memory", int, "an integer >= 0")
        if v < 0:
            _fail(f"memory.{key}", f"must be an integer >= 0, got {v!r}")
    matrix = _get(results, "sr_matrix", "")
    _typed(matrix, "stages", "sr_matrix", list, "a list of stage numbers")
    _strings(matrix, "categories", "sr_matrix")
    rows = _typed(matrix, "sr", "sr_matrix", list, "a list of rows")
    for i, row in enumerate(rows):
        if not isinstance(row, list) or not all(v is None or _is_number(v) for v in row):
            _fail(f"sr_matrix.sr[{i}]", f"must be a list of percentages or nulls, got {row!r}")
    _check_derived(results)


def _check_derived(d: Mapping[str, Any]) -> None:
    stored = _from_json(d)
    computed = _from_json(d)
    computed.stages = [StageResult.from_eval(s.stage, s.categories, s.new_categories, s.per_category,
                                             s.train_seconds) for s in stored.stages]
    computed.finalize()
    for i, (a, b) in enumerate(zip(stored.stages, computed.stages, strict=True)):
        for key in ("sr", "spl", "sr_new", "sr_old"):
            _close(getattr(a, key), getattr(b, key), f"stages[{i}].{key}")
    for key in ("sr", "spl"):
        _close(getattr(stored.avg, key), getattr(computed.avg, key), f"avg.{key}")
        _close(getattr(stored.last, key), getattr(computed.last, key), f"last.{key}")
    _close(stored.forgetting, computed.forgetting, "forgetting")
    want, got = computed.sr_matrix, stored.sr_matrix
    if got.stages != want.stages or got.categories != want.categories or len(got.sr) != len(want.sr):
        _fail("sr_matrix", f"does not match the stages (expected stages {want.stages}, categories {want.categories})")
    for i, (row, want_row) in enumerate(zip(got.sr, want.sr, strict=True)):
        if len(row) != len(want_row):
            _fail(f"sr_matrix.sr[{i}]", f"must have {len(want_row)} entries, got {len(row)}")
        for j, (v, w) in enumerate(zip(row, want_row, strict=True)):
            _close(v, w, f"sr_matrix.sr[{i}][{j}]")


# ---- files ---------------------------------------------------------------------------------------------
def save_results(path: str | Path, results: RunResults | Mapping[str, Any]) -> Path:
    """Validate and write results.json atomically; `path` is the file or its run folder. Returns the file."""
    path = Path(path)
    if path.is_dir() or not path.suffix:
        path = path / RESULTS_FILE
    doc = results.to_json() if isinstance(results, RunResults) else dict(results)
    validate_results(doc)
    try:
        text = json.dumps(doc, indent=2, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ResultsError(f"results: not JSON-serialisable ({e}); check hyperparameters and extra stage "
                           "keys") from None
    return atomic_write_text(path, text + "\n")


def load_results(path: str | Path) -> RunResults:
    """Read and validate results.json (`path` is the file or its run folder), finalized (intervals computed).

    A results.json written before per-episode records were kept gets them from the run folder's
    `stage_<k>/evaluation.json` where those exist and agree with it (`attach_stage_episodes`)."""
    path = Path(path)
    if path.is_dir():
        path = path / RESULTS_FILE
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise ResultsError(f"results: no file {path}") from None
    except json.JSONDecodeError as e:
        raise ResultsError(f"results: {path} is not valid JSON ({e})") from None
    try:
        run = RunResults.from_json(doc)
    except ResultsError as e:
        raise ResultsError(f"{e} (in {path})") from None
    attach_stage_episodes(run, path.parent)
    return run.finalize()


def attach_stage_episodes(run: RunResults, run_dir: str | Path) -> int:
    """Fill missing per-episode records of `run` from `<run_dir>/stage_<k>/evaluation.json` (the stage
    runner's evaluation records); a category is filled only when its records there match its episode count
    and SR / SPL. Returns how many categories were filled."""
    filled = 0
    for k, stage in enumerate(run.stages, start=1):
        missing = [c for c, r in stage.per_category.items() if r.per_episode is None]
        path = Path(run_dir) / f"stage_{k}" / "evaluation.json"
        if not missing or not path.is_file():
            continue
        try:
            episodes = json.loads(path.read_text()).get("episodes") or []
        except (json.JSONDecodeError, AttributeError):
            continue
        for category in missing:
            result = stage.per_category[category]
            records = EpisodeOutcomes.from_records([e for e in episodes if e.get("category") == category])
            n = len(records.episode_id)
            if n and n == result.episodes and abs(100.0 * sum(records.success) / n - result.sr) <= TOLERANCE \
                    and abs(100.0 * sum(records.spl) / n - result.spl) <= TOLERANCE:
                result.per_episode = records
                filled += 1
    return filled

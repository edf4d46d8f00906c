"""95 % intervals of SR / SPL and the verdict of a comparison: holds, fails or undecided.

Why a module: every SR / SPL the project reports carries an interval, and a claim that one method beats
another is decided by the interval of their difference, so `results.json`, `report.md`, the benchmark table
and the quality bars must compute them one way.

- **One category after one stage** (a cell of the SR matrix): the Wilson score interval of its successes out of
  its episodes (`scipy.stats.binomtest(k, n).proportion_ci(method="wilson")`, via
  `wilson_interval`). Its SPL, which is not a proportion, gets the bootstrap below.
- **Everything aggregated** (a stage's SR / SPL and its new / old-category SR, Avg, Last, a mean over seeds,
  a difference between two methods): a seeded percentile bootstrap in numpy. One resample draws, for every
  category, its evaluation episodes with replacement (stratified: each category keeps its count, so a stage
  stays a mean over categories) and, for a group of seeds, the seeds with replacement. Draws are keyed, not
  taken in sequence: episodes by (category, episode ids), seeds by the set of seed values, each key seeding its
  own `numpy.random.default_rng([BOOTSTRAP_SEED, crc32(key)])`. So the same episodes get the same draw in
  every stage and in every run evaluated on them (differences between methods are paired by episode, and by
  seed when both have the same seeds), and an interval does not depend on which other runs are in a table.
  The interval is the 2.5th and 97.5th percentile of the statistic over `BOOTSTRAP_RESAMPLES` resamples.
- **Few seeds.** Drawing n seeds with replacement gives their mean the spread of the plug-in variance,
  (n − 1)/n of the unbiased one: half of it for two seeds, two thirds for three (the percentile bootstrap over
  runs as the field uses it, e.g. rliable; no correction here: a rescaled seed part, tried, leaves [0, 100]
  when two seeds disagree widely). So the seed part of an interval over two seeds is too narrow, and with one
  seed the interval is conditional on that training seed (the episodes' noise only): read verdicts on fewer
  than three seeds as provisional.
- **Differences between continual methods** (the quality bars and the claims) use the seeds both have when
  they share any (`shared_seeds`): runs of one seed start from the same stage-1 policy, so a seed that only one
  side has would add its own policy and training noise to the difference, not the method's effect; the
  difference's `seeds` says which were used. Methods with no seed in common are compared unpaired. (A
  stage-1 setting, `continual.stage1_compare`, stays the mean over all its records.)
- **Scope.** The evaluation episodes are a fixed set (the preset's unseen houses), and episodes are drawn as
  independent within a category; episodes of one house are correlated, so an interval speaks for these
  houses' episodes, not for houses in general. `HouseBootstrap` draws houses instead of episodes as a
  sensitivity read (`benchmark_table.py --resample houses`).
- **Without per-episode records** (a results.json written before they were kept, with no stage
  `evaluation.json` to fill them from): a category's SR is resampled from its counts (sr x episodes / 100
  successes), unpaired (drawn apart per run and stage); its SPL has no interval (None).
- **Verdict** of a difference (claim minus what it must beat): "holds" when the whole interval is above 0,
  "fails" when it is below 0, "undecided" when it contains 0.

Examples:
    >>> from continual.intervals import Bootstrap, avg_statistic, wilson_interval
    >>> wilson_interval(5, 10)
    [23.7, 76.3]
    >>> from continual.results import RunResults, StageResult
    >>> cell = {"bed": {"sr": 60.0, "spl": 30.0, "episodes": 10}}
    >>> run = RunResults(arch="rnn", method="finetune", split="hm3d", preset="tiny", seed=0,
    ...                  stages=[StageResult.from_eval(1, ["bed"], ["bed"], cell, 1.0)]).finalize()
    >>> run.avg.sr, run.avg.sr_ci95  # 6 of 10 successes, resampled 2,000 times
    (60.0, [30.0, 90.0])
    >>> Bootstrap().estimate([run], avg_statistic("sr")).value
    60.0
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from continual.results import CategoryResult, RunResults, StageResult

__all__ = ["BOOTSTRAP_RESAMPLES", "BOOTSTRAP_SEED", "FAILS", "HOLDS", "LEVEL", "NOT_MEASURED", "UNDECIDED",
           "Bootstrap", "Estimate", "HouseBootstrap", "MissingEpisodes", "avg_statistic", "category_successes",
           "format_ci", "format_pm", "last_statistic", "shared_seeds", "stage_statistic", "wilson_interval"]

LEVEL = 0.95
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0
HOLDS, FAILS, UNDECIDED, NOT_MEASURED = "holds", "fails", "undecided", "unmeasured"

Cell = Callable[[int, str, str], Any]
"""(stage position, category, "sr" | "spl") -> that cell's value (a float) or its resamples (an array)"""
Statistic = Callable[[Sequence["StageResult"], Cell], Any]
"""(a run's stages, cell) -> a number built from cells with + - * / (so it maps floats and arrays alike)"""


class MissingEpisodes(LookupError):
    """A statistic needs per-episode records (or episodes at all) that a cell does not have."""


@dataclass(frozen=True)
class Estimate:
    """A point value with its 95 % interval (None where it cannot be computed), in SR / SPL points."""

    value: float
    low: float | None = None
    high: float | None = None
    seeds: tuple[int, ...] | None = None
    """a difference's: the training seeds it was computed on (`shared_seeds`); None elsewhere"""

    @property
    def ci(self) -> list[float] | None:
        """[low, high] rounded to 0.1 (as stored in results.json), or None."""
        return None if self.low is None else [round(self.low, 1), round(self.high, 1)]

    def verdict(self) -> str:
        """For a difference (claim minus what it must beat): holds, fails or undecided by its interval."""
        if self.low is None:
            return NOT_MEASURED
        if self.low > 0:
            return HOLDS
        if self.high < 0:
            return FAILS
        return UNDECIDED


def wilson_interval(successes: int, n: int, level: float = 0.95) -> list[float]:
    """[low, high] in percent: the Wilson score interval of `successes` out of `n` (scipy.stats)."""
    from scipy.stats import binomtest

    if n <= 0:
        raise ValueError("an interval needs at least one episode")
    ci = binomtest(int(successes), int(n)).proportion_ci(confidence_level=level, method="wilson")
    return [round(100.0 * float(ci.low), 1), round(100.0 * float(ci.high), 1)]


def format_ci(value: float | None, ci: Sequence[float] | None, digits: int = 1) -> str:
    """"37.5 [28.1, 46.9]"; the value alone without an interval; "-" without a value."""
    if value is None:
        return "-"
    text = f"{value:.{digits}f}"
    return text if ci is None else f"{text} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"


def format_pm(value: float | None, ci: Sequence[float] | None, digits: int = 1) -> str:
    """"37.5 ± 9.4": ± the larger distance from the value to a bound of its interval (bounds can be
    asymmetric near 0 and 100, so this never understates the interval); the value alone without one."""
    if value is None:
        return "-"
    if ci is None:
        return f"{value:.{digits}f}"
    return f"{value:.{digits}f} ± {max(value - ci[0], ci[1] - value, 0.0):.{digits}f}"


# ---- per-category data ------------------------------------------------------------------------------------
def category_successes(result: CategoryResult) -> int:
    """Successful episodes of a cell: counted from its per-episode records, else sr x episodes / 100."""
    if result.per_episode is not None:
        return int(sum(result.per_episode.success))
    return int(round(result.sr * result.episodes / 100.0))


def _episode_values(result: CategoryResult, metric: str) -> tuple[np.ndarray, tuple[str, ...] | None]:
    """A cell's per-episode values in percent, ordered by episode id, and those ids (None: reconstructed from
    counts, which only SR can be)."""
    if result.episodes <= 0:
        raise MissingEpisodes("a category with no episodes")
    records = result.per_episode
    if records is None:
        if metric != "sr":
            raise MissingEpisodes(f"{metric} needs per-episode records")
        k = category_successes(result)
        return np.array([100.0] * k + [0.0] * (result.episodes - k)), None
    order = sorted(range(len(records.episode_id)), key=records.episode_id.__getitem__)
    raw = records.success if metric == "sr" else records.spl
    return (np.array([100.0 * float(raw[i]) for i in order]),
            tuple(records.episode_id[i] for i in order))


def category_intervals(result: CategoryResult, category: str, bootstrap: Bootstrap | None = None
                       ) -> tuple[list[float] | None, list[float] | None]:
    """(Wilson interval of SR, bootstrap interval of SPL) of one cell; None where it cannot be computed (no
    episodes; SPL without per-episode records)."""
    sr_ci = wilson_interval(category_successes(result), result.episodes) if result.episodes > 0 else None
    try:
        values, ids = _episode_values(result, "spl")
    except MissingEpisodes:
        return sr_ci, None
    draw = (bootstrap or Bootstrap())._draw(_episodes_key(category, ids), len(values))
    low, high = _percentiles(values[draw].mean(axis=1), LEVEL)
    return sr_ci, [round(low, 1), round(high, 1)]


def _episodes_key(category: str, ids: tuple[str, ...] | None, unpaired: str | None = None) -> str:
    if ids is None:
        if unpaired is None:
            raise MissingEpisodes("unpaired resampling needs the run's identity")
        return f"unpaired|{unpaired}|{category}"
    return "episodes|" + category + "|" + "|".join(ids)


def _percentiles(replicates: np.ndarray, level: float) -> tuple[float, float]:
    tail = 100.0 * (1.0 - level) / 2.0
    low, high = np.percentile(replicates, [tail, 100.0 - tail])
    return float(low), float(high)


# ---- statistics ----------------------------------------------------------------------------------------------
def _stage_mean(stages: Sequence[StageResult], cell: Cell, index: int, metric: str, which: str) -> Any:
    stage = stages[index]
    names = {"all": stage.categories, "new": stage.new_categories,
             "old": [c for c in stage.categories if c not in stage.new_categories]}[which]
    if not names:
        raise MissingEpisodes(f"stage {index + 1} has no {which} categories")
    return sum(cell(index, c, metric) for c in names) / len(names)


def stage_statistic(index: int, metric: str = "sr", which: str = "all") -> Statistic:
    """The mean `metric` over a stage's categories (`which`: all, new or old); `index` a list position, -1 the
    last stage."""
    if which not in ("all", "new", "old"):
        raise ValueError(f"unknown category set {which!r} (expected one of: all, new, old)")

    def statistic(stages: Sequence[StageResult], cell: Cell) -> Any:
        position = index + len(stages) if index < 0 else index
        if not 0 <= position < len(stages):
            raise IndexError(f"stage position {index} of a run with {len(stages)} stages")
        return _stage_mean(stages, cell, position, metric, which)
    return statistic


def avg_statistic(metric: str = "sr") -> Statistic:
    """The paper's Avg: the mean over stages of the stage `metric`."""
    def statistic(stages: Sequence[StageResult], cell: Cell) -> Any:
        return sum(_stage_mean(stages, cell, k, metric, "all") for k in range(len(stages))) / len(stages)
    return statistic


def last_statistic(metric: str = "sr") -> Statistic:
    """The paper's Last: the final stage's `metric`."""
    return stage_statistic(-1, metric)


def shared_seeds(runs_a: Sequence[RunResults], runs_b: Sequence[RunResults]
                 ) -> tuple[list[RunResults], list[RunResults]]:
    """Both sides' runs restricted to the training seeds both have, or unchanged when they share none."""
    common = {r.seed for r in runs_a} & {r.seed for r in runs_b}
    if not common:
        return list(runs_a), list(runs_b)
    return [r for r in runs_a if r.seed in common], [r for r in runs_b if r.seed in common]


def run_token(run: RunResults) -> str:
    """What tells runs apart in an unpaired draw (method, ablations, arch, split, preset, seed, stage order)."""
    return "|".join([run.label, run.arch, run.split, run.preset, str(run.seed),
                     "-".join(str(k) for k in run.stage_order)])


# ---- the bootstrap -------------------------------------------------------------------------------------------
class Bootstrap:
    """Percentile bootstrap over episodes (stratified by category) and seeds; see the module docstring.

    Keyword Args:
        resamples (int): number of resamples. Defaults to `BOOTSTRAP_RESAMPLES` (2,000).
        seed (int): base seed of every keyed draw. Defaults to `BOOTSTRAP_SEED` (0).
        level (float): confidence level. Defaults to `LEVEL` (0.95).
    """

    def __init__(self, *, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED,
                 level: float = LEVEL) -> None:
        if resamples < 1:
            raise ValueError(f"resamples must be >= 1, got {resamples}")
        if not 0.0 < level < 1.0:
            raise ValueError(f"level must be in (0, 1), got {level}")
        self.resamples, self.seed, self.level = int(resamples), int(seed), float(level)
        self._draws: dict[tuple[str, int], np.ndarray] = {}
        self._cells: dict[tuple[int, int, str, str, str | None], np.ndarray] = {}
        self._kept: list[Any] = []  # keeps cached stages alive, so their ids stay theirs

    def _draw(self, key: str, n: int) -> np.ndarray:
        """(resamples, n) indices into n items, the same for the same key."""
        if (key, n) not in self._draws:
            rng = np.random.default_rng([self.seed, zlib.crc32(key.encode())])
            self._draws[key, n] = rng.integers(0, n, size=(self.resamples, n))
        return self._draws[key, n]

    def _cell(self, stages: Sequence[StageResult], index: int, category: str, metric: str,
              token: str | None) -> np.ndarray:
        """Resamples of one cell's mean (percent): its episodes drawn with replacement."""
        cache_key = (id(stages[index]), index, category, metric, token)
        if cache_key not in self._cells:
            values, ids = _episode_values(stages[index].per_category[category], metric)
            key = _episodes_key(category, ids, None if token is None else f"{token}|{index}")
            self._cells[cache_key] = values[self._draw(key, len(values))].mean(axis=1)
            self._kept.append(stages[index])
        return self._cells[cache_key]

    @staticmethod
    def _point_cell(stages: Sequence[StageResult]) -> Cell:
        return lambda k, c, m: float(getattr(stages[k].per_category[c], m))

    def stage_replicates(self, stages: Sequence[StageResult], statistic: Statistic,
                         token: str | None = None) -> np.ndarray:
        """Resamples of `statistic` of one run's stages; `token` (`run_token`) allows unpaired draws of cells
        without per-episode ids (`MissingEpisodes` without it)."""
        return np.asarray(statistic(stages, lambda k, c, m: self._cell(stages, k, c, m, token)), dtype=float)

    def replicates(self, runs: Sequence[RunResults], statistic: Statistic) -> np.ndarray:
        """Resamples of the mean over `runs` (the seeds of one entry) of `statistic`: episodes and seeds drawn."""
        if not runs:
            raise MissingEpisodes("no runs")
        runs = sorted(runs, key=lambda r: r.seed)
        per_run = np.stack([self.stage_replicates(r.stages, statistic, run_token(r)) for r in runs])
        if len(runs) == 1:
            return per_run[0]
        seeds = self._draw("seeds|" + ",".join(str(r.seed) for r in runs), len(runs))
        return per_run[seeds, np.arange(self.resamples)[:, None]].mean(axis=1)

    def point(self, runs: Sequence[RunResults], statistic: Statistic) -> float:
        """The mean over `runs` of `statistic` on the stored per-category values."""
        return float(np.mean([statistic(r.stages, self._point_cell(r.stages)) for r in runs]))

    def interval(self, replicates: np.ndarray) -> tuple[float, float]:
        return _percentiles(replicates, self.level)

    def stage_estimate(self, stages: Sequence[StageResult], statistic: Statistic, token: str | None = None
                       ) -> Estimate:
        """`statistic` of one run's stages with its interval (none where a cell lacks what it needs)."""
        value = float(statistic(stages, self._point_cell(stages)))
        try:
            return Estimate(value, *self.interval(self.stage_replicates(stages, statistic, token)))
        except MissingEpisodes:
            return Estimate(value)

    def estimate(self, runs: Sequence[RunResults], statistic: Statistic) -> Estimate:
        """The mean over `runs` (seeds) of `statistic`, with its interval over episodes and seeds."""
        value = self.point(runs, statistic)
        try:
            return Estimate(value, *self.interval(self.replicates(runs, statistic)))
        except MissingEpisodes:
            return Estimate(value)

    def difference(self, runs_a: Sequence[RunResults], statistic_a: Statistic, runs_b: Sequence[RunResults],
                   statistic_b: Statistic | None = None, *, margin: float = 0.0) -> Estimate:
        """A - B - margin, where A and B are means over their runs: its interval uses the same episode draws
        for both (paired where they share episodes) and, for equal seed sets, the same seed draws. Its `seeds`
        are those of the runs given (a comparison of continual methods gives the seeds both have:
        `shared_seeds`)."""
        statistic_b = statistic_b or statistic_a
        seeds = tuple(sorted({r.seed for r in runs_a} | {r.seed for r in runs_b}))
        value = self.point(runs_a, statistic_a) - self.point(runs_b, statistic_b) - margin
        try:
            reps = self.replicates(runs_a, statistic_a) - self.replicates(runs_b, statistic_b) - margin
            return Estimate(value, *self.interval(reps), seeds=seeds)
        except MissingEpisodes:
            return Estimate(value, seeds=seeds)


class HouseBootstrap(Bootstrap):
    """The same bootstrap with houses, not episodes, as the unit: each resample draws the evaluation houses with
    replacement (one draw for every cell, stage, run and method), and a cell's mean weights each of its
    episodes by how often its house was drawn. Seeds are drawn as in `Bootstrap`.

    Why: episodes of one house share its layout and furniture, so they are not independent; this interval
    speaks for houses like these rather than for these houses' episodes (the module docstring's "Scope"). It is
    a sensitivity read beside the issue's episode bootstrap, not a replacement: `benchmark_table.py --resample
    houses` prints the bars and claims with it.

    Args:
        houses: {episode id: its house} for every episode the statistics read (`continual.benchmark_table.
            episode_houses` reads it from committed evaluation records); a missing id raises `MissingEpisodes`.

    A resample in which no drawn house has an episode of some cell leaves that cell (and the statistic) NaN; the
    percentiles skip such resamples, and `skipped` counts them.
    """

    def __init__(self, houses: Mapping[str, Any], **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.houses = {str(k): str(v) for k, v in houses.items()}
        self._house_ids = sorted(set(self.houses.values()))
        self._index = {h: i for i, h in enumerate(self._house_ids)}
        if not self._house_ids:
            raise ValueError("HouseBootstrap needs the house of at least one episode")
        draw = self._draw("houses|" + "|".join(self._house_ids), len(self._house_ids))
        self._weights = np.stack([np.bincount(row, minlength=len(self._house_ids)) for row in draw]).astype(float)
        self.skipped = 0

    def _cell(self, stages: Sequence[StageResult], index: int, category: str, metric: str,
              token: str | None) -> np.ndarray:
        cache_key = (id(stages[index]), index, category, metric, token)
        if cache_key not in self._cells:
            values, ids = _episode_values(stages[index].per_category[category], metric)
            if ids is None:
                raise MissingEpisodes("resampling houses needs per-episode records")
            missing = [i for i in ids if i not in self.houses]
            if missing:
                raise MissingEpisodes(f"no house known for episode {missing[0]}")
            weights = self._weights[:, [self._index[self.houses[i]] for i in ids]]
            with np.errstate(invalid="ignore", divide="ignore"):
                self._cells[cache_key] = (weights * values).sum(axis=1) / weights.sum(axis=1)
            self._kept.append(stages[index])
        return self._cells[cache_key]

    def interval(self, replicates: np.ndarray) -> tuple[float, float]:
        kept = replicates[~np.isnan(replicates)]
        self.skipped = int(replicates.size - kept.size)
        if kept.size == 0:
            raise MissingEpisodes("no resample drew a house with episodes of every cell")
        return _percentiles(kept, self.level)


def stage_intervals(stages: Sequence[StageResult], index: int, bootstrap: Bootstrap | None = None,
                    token: str | None = None) -> dict[str, list[float] | None]:
    """{sr_ci95, spl_ci95, sr_new_ci95, sr_old_ci95} of `stages[index]` (None where it cannot be computed,
    e.g. sr_old at the first stage); `token` as in `Bootstrap.stage_replicates`."""
    bootstrap = bootstrap or Bootstrap()
    out: dict[str, list[float] | None] = {}
    for key, metric, which in (("sr_ci95", "sr", "all"), ("spl_ci95", "spl", "all"), ("sr_new_ci95", "sr", "new"),
                               ("sr_old_ci95", "sr", "old")):
        try:
            out[key] = bootstrap.stage_estimate(stages, stage_statistic(index, metric, which), token).ci
        except MissingEpisodes:
            out[key] = None
    return out


def ci_or_none(value: Any) -> list[float] | None:
    """A stored interval read back: [low, high] as floats, or None."""
    return None if value is None else [float(value[0]), float(value[1])]


def check_ci(value: Any) -> str | None:
    """Why a stored interval is malformed (None when it is null or [low, high] with 0 <= low <= high <= 100)."""
    if value is None:
        return None
    if not isinstance(value, (list, tuple)) or len(value) != 2 or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        return f"must be [low, high] or null, got {value!r}"
    if not 0.0 <= value[0] <= value[1] <= 100.0:
        return f"must be [low, high] with 0 <= low <= high <= 100, got {list(value)!r}"
    return None


def interval_method() -> Mapping[str, Any]:
    """How the intervals of results.json were computed (written beside them)."""
    return {"level": LEVEL, "category_sr": "wilson", "aggregates": "percentile bootstrap over episodes "
            "(stratified by category) and seeds", "resamples": BOOTSTRAP_RESAMPLES, "seed": BOOTSTRAP_SEED}

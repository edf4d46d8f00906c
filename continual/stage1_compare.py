"""Two stage-1 settings compared on the same episodes: the difference of their SR with a paired 95 % interval.

Why: two settings evaluated on the same 75 episodes are compared far more sharply episode by episode than by
whether their Wilson intervals overlap (each interval carries the episodes' difficulty, which the difference
cancels). A setting is one record (one training seed) or several (a mean over seeds); each record is a
committed `benchmarks/stage1/<name>/` folder (`continual.stage1_records`).

- The difference, A − B (mean over A's records minus mean over B's), gets the project's bootstrap
  (`continual.intervals.Bootstrap`): episodes drawn with replacement within each category, the same draw for
  both settings (paired), and the seeds of each setting drawn too; the verdict is **holds** (A better),
  **fails** (A worse) or **undecided** by that interval.
- With one record on each side, the episodes are also counted by outcome pair (both succeed, only A, only B,
  neither) with the exact McNemar test (`scipy.stats.binomtest` on the discordant pairs).
- **Decoding draws.** Records of the same training seed with different decoding seeds (`evaluate_policy.py
  --seed d` with sampled actions; a record's `decoding_seed`, 0 where it has none) are draws of one policy
  on the same episodes: each episode's success and SPL are averaged over the seed's draws first (a success
  of 0.25 is one of four draws), so the bootstrap still draws episodes and training seeds, and the sampling
  noise of single draws is averaged out instead of counted as if it were a seed. Why: with sampled actions a
  success is close to a coin flip in many episodes, and one draw moves a 75-episode SR by several points.

Examples:
    >>> a = [{"episode_id": f"e{i}", "category": "bed", "success": i < 6, "spl": 0.5 * (i < 6)} for i in range(10)]
    >>> b = [{**e, "success": e["episode_id"] in ("e0", "e7"), "spl": 0.0} for e in a]
    >>> c = compare_settings([("A", 0, a)], [("B", 0, b)])
    >>> c["difference"]["value"], c["episodes"], c["pairs"]["only_a"], c["pairs"]["only_b"]
    (40.0, 10, 5, 1)
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from continual.intervals import Bootstrap, stage_statistic
from continual.results import CategoryResult, EpisodeOutcomes, RunResults, StageResult

Setting = Sequence[tuple]
"""one setting: (name, training seed, per-episode records[, decoding seed (default 0)]) for each record"""


class CompareError(ValueError):
    """Records that cannot be compared (other episodes, a repeated seed, an empty setting)."""


def read_record(path: str | Path) -> tuple[str, int, list[dict[str, Any]], int]:
    """(name, training seed, per-episode records, decoding seed) of a committed stage-1 record folder."""
    folder = Path(path)
    summary_path, episodes_path = folder / "summary.json", folder / "episodes.json"
    if not summary_path.is_file() or not episodes_path.is_file():
        raise CompareError(f"{folder} is not a stage-1 record (summary.json and episodes.json expected)")
    summary = json.loads(summary_path.read_text())
    return (folder.name, int(summary["seed"]), json.loads(episodes_path.read_text()),
            int(summary.get("decoding_seed") or 0))


def _decoding_seed(record: tuple) -> int:
    return int(record[3]) if len(record) > 3 else 0


def _run(name: str, seed: int, draws: Sequence[Sequence[Mapping[str, Any]]]) -> RunResults:
    """One training seed's result: per episode, success and SPL averaged over its decoding draws."""
    categories = sorted({str(e["category"]) for e in draws[0]})
    by_draw = [{str(e["episode_id"]): e for e in episodes} for episodes in draws]
    per_category = {}
    for category in categories:
        ids = sorted(str(e["episode_id"]) for e in draws[0] if e["category"] == category)
        success = [sum(float(bool(d[i]["success"])) for d in by_draw) / len(draws) for i in ids]
        spl = [sum(float(d[i]["spl"]) for d in by_draw) / len(draws) for i in ids]
        per_category[category] = CategoryResult(
            sr=100.0 * sum(success) / len(ids), spl=100.0 * sum(spl) / len(ids), episodes=len(ids),
            per_episode=EpisodeOutcomes(episode_id=ids, success=success, spl=spl))
    stage = StageResult.from_eval(1, categories, categories, per_category, 0.0)
    return RunResults(arch="-", method=name, split="-", preset="-", seed=seed, stages=[stage])


def _runs(setting: Setting) -> list[RunResults]:
    """One `RunResults` per training seed of the setting, its decoding draws merged."""
    seeds: dict[int, list[tuple]] = {}
    for record in setting:
        seeds.setdefault(int(record[1]), []).append(record)
    return [_run(" + ".join(r[0] for r in records), seed, [r[2] for r in records])
            for seed, records in sorted(seeds.items())]


def _check(a: Setting, b: Setting) -> frozenset[str]:
    if not a or not b:
        raise CompareError("each setting needs at least one record")
    episode_sets = {r[0]: frozenset(str(e["episode_id"]) for e in r[2]) for r in (*a, *b)}
    first_name, first = next(iter(episode_sets.items()))
    for name, ids in episode_sets.items():
        if ids != first:
            raise CompareError(f"{name} was evaluated on other episodes than {first_name} ({len(ids ^ first)} "
                               f"differ): a paired comparison needs the same episodes")
    for side, setting in (("A", a), ("B", b)):
        draws = [(int(r[1]), _decoding_seed(r)) for r in setting]
        if len(set(draws)) != len(draws):
            raise CompareError(f"setting {side} repeats a (training seed, decoding seed) pair ({draws}): a setting "
                               f"is a mean over training seeds, each over distinct decoding draws")
    return first


def compare_settings(a: Setting, b: Setting, bootstrap: Bootstrap | None = None) -> dict[str, Any]:
    """{"a", "b": {records, seeds, sr, sr_ci95}, "difference": {value, ci95, verdict}, "episodes",
    "pairs" (one record each side: both / only_a / only_b / neither, mcnemar_p)}; SR in percent."""
    from scipy.stats import binomtest

    episodes = _check(a, b)
    bootstrap = bootstrap or Bootstrap()
    statistic = stage_statistic(0, "sr")
    runs_a, runs_b = _runs(a), _runs(b)
    out: dict[str, Any] = {"episodes": len(episodes)}
    for key, setting, runs in (("a", a, runs_a), ("b", b, runs_b)):
        estimate = bootstrap.estimate(runs, statistic)
        draws: dict[str, list[int]] = {}
        for record in setting:
            draws.setdefault(str(record[1]), []).append(_decoding_seed(record))
        out[key] = {"records": [r[0] for r in setting], "seeds": sorted({int(r[1]) for r in setting}),
                    "decoding_seeds": {seed: sorted(d) for seed, d in draws.items()},
                    "sr": round(estimate.value, 2), "sr_ci95": estimate.ci}
    difference = bootstrap.difference(runs_a, statistic, runs_b)
    out["difference"] = {"value": round(difference.value, 2), "ci95": difference.ci, "verdict": difference.verdict()}
    if len(a) == len(b) == 1:
        success_a = {str(e["episode_id"]): bool(e["success"]) for e in a[0][2]}
        success_b = {str(e["episode_id"]): bool(e["success"]) for e in b[0][2]}
        pairs = {"both": 0, "only_a": 0, "only_b": 0, "neither": 0}
        for episode in episodes:
            sa, sb = success_a[episode], success_b[episode]
            pairs["both" if sa and sb else "only_a" if sa else "only_b" if sb else "neither"] += 1
        discordant = pairs["only_a"] + pairs["only_b"]
        pairs["mcnemar_p"] = round(binomtest(pairs["only_a"], discordant).pvalue, 4) if discordant else 1.0
        out["pairs"] = pairs
    return out


def format_comparison(c: Mapping[str, Any]) -> str:
    """The comparison as a few lines of text."""
    def side(key: str) -> str:
        s = c[key]
        ci = s["sr_ci95"]
        draws = sum(len(d) for d in s["decoding_seeds"].values())
        per_seed = f", {draws} decoding draws" if draws > len(s["seeds"]) else ""
        return (f"{key.upper()}: SR {s['sr']:.1f} [{ci[0]:.1f}, {ci[1]:.1f}] over seeds {s['seeds']}{per_seed} "
                f"({', '.join(s['records'])})")
    d = c["difference"]
    lines = [side("a"), side("b"),
             f"A - B: {d['value']:+.1f} [{d['ci95'][0]:+.1f}, {d['ci95'][1]:+.1f}] on {c['episodes']} paired "
             f"episodes (95 % bootstrap over episodes and seeds): {d['verdict']}"]
    if "pairs" in c:
        p = c["pairs"]
        lines.append(f"episodes: both succeed {p['both']}, only A {p['only_a']}, only B {p['only_b']}, neither "
                     f"{p['neither']}; exact McNemar p = {p['mcnemar_p']:.3f}")
    return "\n".join(lines)

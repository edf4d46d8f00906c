"""The committed benchmark: commit_run, the methods with their seeds, the paper's five claims, the --json
document and README's generated block (synthetic runs written by the project's own result writers)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from cnav_sapien.splits import seen_categories, stage_categories
from continual.benchmark_commit import CommitError, commit_run, index_markdown
from continual.benchmark_table import (
    README_BLOCK,
    benchmark_document,
    claims_by_arch,
    find_runs,
    method_summaries,
    readme_benchmark_block,
    run_commands,
    timing_markdown,
)
from continual.claims import CLAIMS, EQUIVALENCE_POINTS
from continual.intervals import FAILS, HOLDS, NOT_MEASURED, UNDECIDED
from continual.results import Memory, ResultsError, RunResults, StageResult, save_results
from continual.tables import generated_block

ROOT = Path(__file__).resolve().parent.parent
EPISODES = 20


def cell(category: str, sr: float, shift: int) -> dict:
    """A category's result after a stage: `sr` % of EPISODES episodes succeed (which ones moves with `shift`;
    the episode ids stay the same, so runs are paired by episode), SPL 0.5 on a success."""
    k = round(sr * EPISODES / 100)
    success = [int((i + shift) % EPISODES < k) for i in range(EPISODES)]
    return {"sr": 100.0 * k / EPISODES, "spl": 50.0 * k / EPISODES, "episodes": EPISODES,
            "per_episode": {"episode_id": [f"hm3d-eval-{category}-{i:02d}" for i in range(EPISODES)],
                            "success": success, "spl": [0.5 * s for s in success]}}


def make_run(method: str, old_sr: float, *, ablations: tuple[str, ...] = (), seed: int = 0, new_sr: float = 60.0,
             arch: str = "bev", preset: str = "small", shift: int = 0) -> RunResults:
    """Four hm3d stages: every category at `new_sr` when it is new, old categories at `old_sr` afterwards; the
    successful episodes move with the seed and `shift`."""
    stages = []
    for k in range(1, 5):
        new = stage_categories("hm3d", k)
        seen = seen_categories("hm3d", k)
        per_category = {c: cell(c, new_sr if c in new else old_sr, 3 * seed + shift) for c in seen}
        stages.append(StageResult.from_eval(k, list(seen), list(new), per_category, train_seconds=10.0))
    return RunResults(arch=arch, method=method, split="hm3d", preset=preset, seed=seed, stages=stages,
                      ablations=list(ablations), stage_order=[1, 2, 3, 4], hyperparameters={"epochs": 2},
                      memory=Memory(buffer_bytes=1_000, raw_replay_bytes=100_000)).finalize()


GRID = [  # (method, ablations, old-category SR, seeds, shift)
    ("finetune", (), 0.0, (0,), 0),  # claim 1 holds: 0.5 x 60 - 0
    ("lwf", (), 0.0, (0,), 0),  # the same as finetune: |lwf - finetune| = 0 < 5, both one-sided parts hold
    ("merge", (), 50.0, (0,), 0),
    ("replay", (), 30.0, (0, 1, 2), 0),
    # other episodes succeed than replay's: claim 2 undecided (35 vs 30); claim 3 fails (merge above replay)
    ("cnav", (), 35.0, (0, 1, 2), 10),
    ("cnav", ("uniform",), 0.0, (0, 1), 0),  # claim 5 holds
    ("cnav", ("no_kd",), 10.0, (0,), 0),  # claim 4 unmeasured: no cnav:no_fr run
]


def write_run(root: Path, run: RunResults) -> Path:
    """A finished run folder as the stage runner leaves it, checkpoints and all."""
    method = run.method + ("-" + "+".join(run.ablations) if run.ablations else "")
    run_dir = root / f"{run.arch}__{method}__{run.split}__{run.preset}__{run.seed}"
    save_results(run_dir, run)
    (run_dir / "config.json").write_text(json.dumps({"identity": {"method": run.method, "seed": run.seed}}))
    for k, stage in enumerate(run.stages, start=1):
        stage_dir = run_dir / f"stage_{k}"
        (stage_dir / "strategy").mkdir(parents=True)
        (stage_dir / "strategy" / "buffer.memmap").write_bytes(b"\0" * 64)
        (stage_dir / "policy.pt").write_bytes(b"checkpoint")
        (stage_dir / "evaluation.json").write_text(json.dumps({"episodes": [], "sr": stage.sr}))
        (stage_dir / "done.json").write_text(json.dumps({"stage": k, "index": k}))
    return run_dir


@pytest.fixture(scope="module")
def runs_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("runs")
    for method, ablations, old_sr, seeds, shift in GRID:
        for seed in seeds:
            write_run(root, make_run(method, old_sr, ablations=ablations, seed=seed, shift=shift))
    return root


@pytest.fixture(scope="module")
def named(runs_dir):
    return find_runs(runs_dir)


def test_methods_grouped_by_entry_with_their_seeds(named):
    methods = method_summaries(named)
    assert [m["method"] for m in methods] == ["finetune", "lwf", "merge", "replay", "cnav", "cnav:no_kd",
                                              "cnav:uniform"]  # METHODS order, then ABLATIONS order
    cnav = methods[4]
    assert cnav["label"] == "C-Nav" and cnav["arch"] == "bev" and cnav["seeds"] == [0, 1, 2]
    assert cnav["runs"] == [f"bev__cnav__hm3d__small__{s}" for s in (0, 1, 2)]
    runs = [r for _, r in named if r.method == "cnav" and not r.ablations]
    mean = sum(r.avg.sr for r in runs) / 3
    assert cnav["avg"]["sr"]["mean"] == pytest.approx(mean, abs=0.01)
    low, high = cnav["avg"]["sr"]["interval"]
    assert low < mean < high
    assert [s["stage"] for s in cnav["stages"]] == [1, 2, 3, 4] and cnav["stages"][0]["sr_old"] is None
    assert cnav["stages"][3]["sr_old"]["mean"] == pytest.approx(35.0)
    assert methods[6]["seeds"] == [0, 1] and methods[6]["label"] == "C-Nav (Uniform)"


def test_claim_verdicts(named):
    claims = {c.number: c for _, _, c in claims_by_arch(named)}
    assert sorted(claims) == [1, 2, 3, 4, 5] and all(c.arch == "bev" for c in claims.values())
    forgets = claims[1]
    assert forgets.verdict == HOLDS and forgets.deciding.difference.low > 0
    assert forgets.deciding.difference.value == pytest.approx(30.0)
    keeps = claims[2]  # 35 vs 30 on the same old episodes, others succeeding: the interval contains 0
    assert keeps.verdict == UNDECIDED and keeps.deciding.difference.low < 0 < keeps.deciding.difference.high
    order = claims[3]
    assert order.verdict == FAILS
    assert order.deciding.what == "replay − merge" and order.deciding.difference.high < 0
    parts = {p.what: p for p in order.parts}
    assert parts[f"lwf − finetune + {EQUIVALENCE_POINTS:g}"].difference.ci == [5.0, 5.0]  # identical outcomes
    assert parts[f"lwf − finetune + {EQUIVALENCE_POINTS:g}"].verdict == HOLDS
    missing = claims[4]
    assert missing.verdict == NOT_MEASURED == "unmeasured" and missing.missing == ("cnav:no_fr",)
    assert missing.present == ("cnav:no_kd",) and missing.deciding is None
    assert missing.ours.startswith("no runs of cnav:no_fr")
    lof = claims[5]
    assert lof.verdict == HOLDS and lof.deciding.difference.low > 0
    assert lof.paper == "LOF 52.8 vs uniform 49.4"  # the paper's HM3D-Bev Adaptive vs Uniform Avg SR


def test_claims_compare_shared_seeds_and_equal_stage_counts():
    """cnav (seeds 0 1 2) against cnav:uniform (0 1) is decided on seeds 0 and 1 and says so; a method whose runs
    have another number of stages leaves the parts that compare with it unmeasured."""
    from continual.claims import evaluate_claims

    runs = [make_run(m, sr, ablations=a, seed=s, shift=sh) for m, a, sr, seeds, sh in GRID for s in seeds]
    lof = next(c for c in evaluate_claims(runs, "bev") if c.number == 5)
    assert lof.to_json()["seeds"] == [0, 1] and lof.ours.endswith("(seeds 0, 1)")
    short = [r if r.method != "merge" else RunResults(
        arch=r.arch, method=r.method, split=r.split, preset=r.preset, seed=r.seed, stages=r.stages[:3],
        stage_order=[1, 2, 3]).finalize() for r in runs]
    parts = {p.what: p for p in next(c for c in evaluate_claims(short, "bev") if c.number == 3).parts}
    assert parts["replay − merge"].verdict == parts["merge − lwf"].verdict == NOT_MEASURED
    assert parts["cnav − replay"].verdict != NOT_MEASURED


def test_json_document_schema(runs_dir):
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "benchmark_table.py"), "--runs", str(runs_dir),
                          "--json"], capture_output=True, text=True, check=True, cwd=ROOT)
    doc = json.loads(out.stdout)
    assert set(doc) == {"runs", "methods", "claims"}
    for m in doc["methods"]:
        assert {"method", "arch", "split", "preset", "seeds", "runs", "avg", "last", "stages"} <= set(m)
        assert set(m["avg"]) == {"sr", "spl"} and set(m["avg"]["sr"]) == {"mean", "interval"}
    assert {m["method"]: m["seeds"] for m in doc["methods"]}["replay"] == [0, 1, 2]
    assert [c["number"] for c in doc["claims"]] == [1, 2, 3, 4, 5]
    for c in doc["claims"]:
        assert {"claim", "arch", "split", "preset", "verdict", "difference", "interval", "paper",
                "paper_difference", "methods", "present", "missing", "parts"} <= set(c)
        assert (c["interval"] is None) == (c["verdict"] == "unmeasured")
    assert [c["verdict"] for c in doc["claims"]] == ["holds", "undecided", "fails", "unmeasured", "holds"]
    assert doc["claims"][1]["paper_difference"] == pytest.approx(42.61 - 32.94)
    assert not list(runs_dir.glob("benchmark.*"))  # --json writes nothing


def test_no_runs_every_claim_unmeasured(tmp_path):
    doc = benchmark_document(find_runs(tmp_path / "none"), "benchmarks/hm3d-small")
    assert doc["methods"] == [] and len(doc["claims"]) == len(CLAIMS)
    assert all(c["verdict"] == "unmeasured" and c["interval"] is None and c["missing"] == c["methods"]
               for c in doc["claims"])
    block = readme_benchmark_block([], "benchmarks/hm3d-small")
    assert "No run is committed under `benchmarks/hm3d-small/` yet: the hm3d `small` grid is unmeasured" in block
    assert block.count("**unmeasured** |") == 5


def test_readme_block_refuses_another_preset(named):
    tiny = ("bev__cnav__hm3d__tiny__0", make_run("cnav", 30.0, preset="tiny"))
    with pytest.raises(ResultsError, match="holds bev__cnav__hm3d__tiny__0"):
        readme_benchmark_block([*named, tiny], "benchmarks/hm3d-small")
    block = readme_benchmark_block(named, "benchmarks/hm3d-small")
    assert "| C-Nav | 0, 1, 2 | 60.0 ± " in block and "| **fails** |" in block


def test_duplicate_seed_is_an_error(named):
    again = ("copy_of_finetune", make_run("finetune", 0.0))
    with pytest.raises(ResultsError, match="seed 0 twice"):
        method_summaries([*named, again])


def test_commit_run_copies_records_only_and_refuses_another_run(tmp_path, runs_dir):
    run_dir = runs_dir / "bev__cnav__hm3d__small__0"
    dest = commit_run(run_dir, tmp_path / "benchmarks", command="python scripts/run_benchmark.py --seeds 0")
    assert dest == tmp_path / "benchmarks" / "hm3d-small" / run_dir.name
    files = sorted(str(p.relative_to(dest)) for p in dest.rglob("*") if p.is_file())
    assert files == ["command.txt", "config.json", "results.json",
                     *[f"stage_{k}/{name}" for k in range(1, 5) for name in ("done.json", "evaluation.json")]]
    assert (dest / "command.txt").read_text() == "python scripts/run_benchmark.py --seeds 0\n"
    index = (dest.parent / "README.md").read_text()
    assert index == index_markdown(dest.parent)
    assert "| `bev__cnav__hm3d__small__0` | bev | cnav | 0 | 1-2-3-4 | 20 | `python scripts/run_benchmark.py" in index
    assert commit_run(run_dir, tmp_path / "benchmarks", command="python scripts/run_benchmark.py --seeds 0") == dest
    other = write_run(tmp_path / "other", make_run("cnav", 10.0))
    with pytest.raises(CommitError, match="holds another run"):
        commit_run(other, tmp_path / "benchmarks", command="x")
    commit_run(other, tmp_path / "benchmarks", command="x", force=True)
    assert [r.stages[1].sr_old for _, r in find_runs(dest.parent)] == [10.0]
    assert not [p for p in dest.parent.iterdir() if p.name.startswith(".")]  # no staging folder left
    (other / "stage_4" / "done.json").unlink()
    with pytest.raises(CommitError, match="stage_4/done.json is missing"):
        commit_run(other, tmp_path / "benchmarks", command="x", force=True)


def test_readme_block_is_the_generated_one():
    """README quotes the committed benchmark: its block must be what benchmark_table.py --write-readme gives."""
    source = "benchmarks/hm3d-small"
    from continual.baseline_records import read_baseline_records

    expected = readme_benchmark_block(find_runs(ROOT / source), source,
                                      baselines=read_baseline_records(ROOT / "benchmarks" / "baselines"),
                                      commands=run_commands(ROOT / source))
    assert generated_block((ROOT / "README.md").read_text(), README_BLOCK) == expected, (
        "README's continual-benchmark block is stale: python scripts/benchmark_table.py --runs "
        "benchmarks/hm3d-small --write-readme")


def test_committed_figure_is_current():
    """README shows benchmarks/hm3d-small/sr_per_stage.png: it must be drawn from the committed runs as they are."""
    from continual.baseline_records import read_baseline_records, zero_shot_summaries
    from continual.benchmark_plot import figure_digest, summaries_digest
    from continual.benchmark_table import BENCHMARK_PNG

    source = ROOT / "benchmarks" / "hm3d-small"
    zero_shot = zero_shot_summaries(read_baseline_records(ROOT / "benchmarks" / "baselines"), split="hm3d",
                                    preset="small")
    assert figure_digest(source / BENCHMARK_PNG) == summaries_digest(method_summaries(find_runs(source)), zero_shot), (
        "benchmarks/hm3d-small/sr_per_stage.png is stale: python scripts/benchmark_table.py --runs "
        "benchmarks/hm3d-small --write-readme")


def test_figure_carries_the_digest_of_what_it_draws(tmp_path, named):
    from continual.benchmark_plot import figure_digest, plot_benchmark, summaries_digest

    methods = method_summaries(named)
    zero_shot = [{"name": "frontier", "record": "frontier_small", "stage_sr": [30.0, 25.0, 20.0, 15.0]}]
    path = plot_benchmark(methods, tmp_path / "sr.png", zero_shot)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert figure_digest(path) == summaries_digest(methods, zero_shot) != summaries_digest(methods)
    fewer = method_summaries(named[:-1])
    assert summaries_digest(fewer, zero_shot) != summaries_digest(methods, zero_shot)
    plot_benchmark(fewer, path)  # redrawn in place
    assert figure_digest(path) == summaries_digest(fewer)
    with pytest.raises(ValueError, match="no method summaries"):
        plot_benchmark([], tmp_path / "empty.png")
    assert not (tmp_path / "empty.png").exists()


def test_committed_benchmark_index_is_current():
    table = ROOT / "benchmarks" / "hm3d-small"
    assert (table / "README.md").read_text() == index_markdown(table), (
        "benchmarks/hm3d-small/README.md is stale: scripts/commit_run.py rewrites it")


def test_timing_rows_come_from_the_stages_timing_and_the_committed_command(tmp_path):
    """README's "where the time went": wall time = the stages' data + train + eval seconds, the evaluation's
    parts as shares of its wall time (worker-seconds over workers), and each run's committed command."""
    run = make_run("finetune", 0.0)
    for stage in run.stages:
        stage.extra["timing_s"] = {"data_s": 60.0, "train_s": 120.0, "eval_s": 300.0, "eval_workers": 2,
                                   "eval_phases_s": {"reset": 30.0, "encode": 120.0, "bev_map": 6.0, "policy": 60.0,
                                                     "env_step": 300.0, "pictures": 0.0, "other": 24.0,
                                                     "total": 540.0, "steps": 6000.0}}
    run_dir = write_run(tmp_path / "runs", run)
    dest = commit_run(run_dir, tmp_path / "benchmarks", command="python scripts/run_benchmark.py --seeds 0")
    named = find_runs(dest.parent)
    table = timing_markdown(named, run_commands(dest.parent))
    # 4 stages x (1 + 2 + 5 min) = 32 min; eval 20 min, 24,000 steps at 20 steps/s; env steps 4 x 150 s = 10 min
    assert f"| `{run_dir.name}` | 32.0 min | 4.0 min | 8.0 min | 20.0 min | 24,000 (20.0 steps/s) |" in table
    assert "env steps 50 %, encoder 20 %, policy 10 %, resets 5 %, start-up and waiting 10 % |" in table
    assert f"- `{run_dir.name}`: `python scripts/run_benchmark.py --seeds 0`" in table
    block = readme_benchmark_block(named, "benchmarks/hm3d-small", commands=run_commands(dest.parent))
    assert table in block
    untimed = [(name, make_run("finetune", 0.0)) for name, _ in named]
    assert timing_markdown(untimed) == "" and "Where each run's time went" not in readme_benchmark_block(
        untimed, "benchmarks/hm3d-small")


def _timed(method: str, seed: int, train_s: float) -> RunResults:
    run = make_run(method, 0.0, seed=seed)
    for stage in run.stages:
        stage.extra["timing_s"] = {"data_s": 0.0, "train_s": train_s, "eval_s": 60.0, "eval_workers": 1,
                                   "eval_phases_s": {"env_step": 30.0, "total": 60.0, "steps": 600.0}}
    return run


def test_readme_times_the_median_run_per_method_the_range_and_the_index_every_run(tmp_path):
    """README's results table gives each method's wall time (median and range over its timed runs) and its
    timing block the breakdown of the one run of median wall time with its command (README does not grow with
    the runs); the benchmark folder's index keeps every run's row."""
    # wall time: 4 stages x (train_s + 60 s): ft 24.0 / 10.7 / 17.3 min, rp 7.3 / 8.7 min
    named = [("ft0", _timed("finetune", 0, 300.0)), ("ft1", _timed("finetune", 1, 100.0)),
             ("ft2", _timed("finetune", 2, 200.0)), ("rp0", _timed("replay", 0, 50.0)),
             ("rp1", _timed("replay", 1, 70.0)), ("old", make_run("cnav", 0.0))]  # "old": no timing recorded
    from continual.benchmark_table import median_timed_run

    assert [name for name, _ in median_timed_run(named)] == ["ft1"]  # 10.7 of 7.3 / 8.7 / 10.7 / 17.3 / 24.0
    assert [name for name, _ in median_timed_run(named[3:5])] == ["rp0"]  # the lower of two
    assert median_timed_run([named[-1]]) == []
    summaries = {m["method"]: m["wall_min"] for m in method_summaries(named)}
    assert summaries["finetune"] == {"median": 17.3, "low": 10.7, "high": 24.0, "runs": 3}
    assert summaries["replay"] == {"median": 8.0, "low": 7.3, "high": 8.7, "runs": 2} and summaries["cnav"] is None
    block = readme_benchmark_block(named, "benchmarks/hm3d-small", commands={"ft1": "cmd-ft1", "ft0": "cmd-ft0"})
    assert "| 17 (11–24) |" in block.split("| Finetuning |")[1].splitlines()[0]
    assert "| 8 (7–9) |" in block.split("| DP |")[1].splitlines()[0]
    assert block.split("| C-Nav |")[1].splitlines()[0].endswith("| - |")
    assert "(of 5 timed;" in block
    assert "| `ft1` | 10.7 min |" in block and "| `ft0` |" not in block and "| `ft2` |" not in block
    assert "- `ft1`: `cmd-ft1`" in block and "cmd-ft0" not in block
    for name, run in named:
        save_results(tmp_path / "hm3d-small" / name / "results.json", run)
    timing = index_markdown(tmp_path / "hm3d-small").split("Where each run's time went")[1]
    assert all(f"| `{n}` | " in timing for n in ("ft0", "ft1", "ft2", "rp0", "rp1"))
    assert "| `old` | " not in timing


def test_resample_houses_prints_the_claims_with_the_houses_drawn(tmp_path):
    """`benchmark_table.py --resample houses --json`: the claims with the evaluation houses (from the stage
    evaluation records) drawn instead of episodes. Finetuning's successes are spread evenly over the 4 houses,
    so claim 1's difference has no spread at all and holds; an episode recorded in two houses is one line."""
    from continual.benchmark_table import episode_houses

    for method, old_sr, shift in (("finetune", 0.0, 0), ("replay", 30.0, 0), ("cnav", 35.0, 10)):
        run = make_run(method, old_sr, shift=shift)
        run_dir = write_run(tmp_path / "runs", run)
        for k, stage in enumerate(run.stages, start=1):
            episodes = [{"episode_id": i, "house_seed": n % 4} for r in stage.per_category.values()
                        for n, i in enumerate(r.per_episode.episode_id)]
            (run_dir / f"stage_{k}" / "evaluation.json").write_text(json.dumps({"episodes": episodes}))
    out = subprocess.run([sys.executable, str(ROOT / "scripts" / "benchmark_table.py"), "--runs",
                          str(tmp_path / "runs"), "--resample", "houses", "--json"], capture_output=True, text=True,
                         check=True, cwd=ROOT)
    doc = json.loads(out.stdout)
    assert doc["resample"] == "houses" and doc["houses"] == 4 and [c["number"] for c in doc["claims"]] == [1, 2, 3,
                                                                                                          4, 5]
    forgets = doc["claims"][0]
    assert forgets["verdict"] == HOLDS and forgets["interval"] == [30.0, 30.0]
    assert doc["claims"][1]["verdict"] != NOT_MEASURED  # cnav and replay both there
    bad = tmp_path / "runs" / "bev__replay__hm3d__small__0" / "stage_2" / "evaluation.json"
    episodes = json.loads(bad.read_text())["episodes"]
    episodes[0]["house_seed"] = 99
    bad.write_text(json.dumps({"episodes": episodes}))
    with pytest.raises(ResultsError, match="elsewhere in house"):
        episode_houses(tmp_path / "runs")


def test_the_tables_and_the_claims_print_one_avg_sr_alike():
    """README shows a method's Avg SR twice (results table, claims table): both round the same unrounded mean once.
    The committed cnav:no_kd seed 0 has Avg SR 26.049999…: rounded to 2 decimals first it read 26.1 in one table
    and 26.0 in the other."""
    from continual.intervals import format_pm

    runs = find_runs(ROOT / "benchmarks" / "hm3d-small")
    avg = {(m["arch"], m["method"]): format_pm(m["avg"]["sr"]["mean"], m["avg"]["sr"]["interval"])
           for m in method_summaries(runs)}
    checked = 0
    for _, _, claim in claims_by_arch(runs):
        for label, estimate in claim.quantities.items():
            method, _, what = label.partition(" ")
            if what == "Avg SR":
                assert avg[(claim.arch, method)] == format_pm(estimate.value, estimate.ci), label
                checked += 1
    assert checked >= 5

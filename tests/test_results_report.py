"""results.json contract, derived metrics, validation, reports and the benchmark table (made-up numbers)."""

from __future__ import annotations

import copy
import csv
import io
import json

import pytest
from matplotlib import image as mpimg

from continual.benchmark_table import benchmark_table, find_results, write_benchmark_table
from continual.report import format_bytes, write_comparison_report, write_report
from continual.results import (
    Memory,
    ResultsError,
    RunResults,
    StageResult,
    load_results,
    save_results,
    validate_results,
)

# hm3d split: stage 1 bed, chair, plant; 2 toilet; 3 tv_monitor; 4 sofa. (sr, spl) per category after each stage.
STAGES = [
    {"bed": (60, 30), "chair": (40, 20), "plant": (50, 25)},
    {"bed": (30, 15), "chair": (20, 10), "plant": (40, 20), "toilet": (70, 35)},
    {"bed": (20, 10), "chair": (30, 15), "plant": (10, 5), "toilet": (40, 20), "tv_monitor": (50, 25)},
    {"bed": (10, 5), "chair": (20, 10), "plant": (30, 15), "toilet": (20, 10), "tv_monitor": (40, 20),
     "sofa": (60, 30)},
]
NEW = [["bed", "chair", "plant"], ["toilet"], ["tv_monitor"], ["sofa"]]


def episodes_of(category: str, sr: float, spl: float, n: int = 10) -> dict:
    """Per-episode records of a cell: sr * n / 100 successes first, each with the SPL that gives `spl`."""
    k = round(sr * n / 100)
    assert k == pytest.approx(sr * n / 100), "made-up SR must be a whole number of successes"
    each = 0.0 if k == 0 else spl * n / (100 * k)
    return {"episode_id": [f"hm3d-eval-{category}-{i:02d}" for i in range(n)], "success": [1] * k + [0] * (n - k),
            "spl": [each] * k + [0.0] * (n - k)}


def make_run(method: str = "cnav", arch: str = "rnn", *, scale: float = 1.0, ablations: tuple[str, ...] = (),
             seed: int = 0, split: str = "hm3d", per_episode: bool = False, episodes: int = 10,
             cells: dict[tuple[int, str], tuple[float, float]] | None = None) -> RunResults:
    """Made-up runs; `cells` replaces (sr, spl) of (stage index, category) after scaling; with `per_episode`
    each cell also holds its episodes (the same ids in every run, so runs are paired)."""
    stages = []
    for k, (per_cat, new) in enumerate(zip(STAGES, NEW, strict=True), start=1):
        values = {c: (cells or {}).get((k - 1, c), (sr * scale, spl * scale)) for c, (sr, spl) in per_cat.items()}
        results = {c: {"sr": sr, "spl": spl, "episodes": episodes} for c, (sr, spl) in values.items()}
        if per_episode:
            for c, r in results.items():
                r["per_episode"] = episodes_of(c, r["sr"], r["spl"], episodes)
        stages.append(StageResult.from_eval(k, list(per_cat), new, results, train_seconds=100.0 * k))
    return RunResults(arch=arch, method=method, split=split, preset="tiny", seed=seed, stages=stages,
                      ablations=list(ablations), stage_order=[1, 2, 3, 4], hyperparameters={"lr": 3e-4, "epochs": 2},
                      memory=Memory(buffer_bytes=3 * 1024 * 1024 // 2, raw_replay_bytes=0)).finalize()


@pytest.fixture
def doc() -> dict:
    return make_run().to_json()


def test_stage_means_by_hand():
    run = make_run()
    s1, s2, s3, s4 = run.stages
    assert (s1.sr, s1.spl, s1.sr_new, s1.sr_old) == (50.0, 25.0, 50.0, None)
    assert (s2.sr, s2.spl, s2.sr_new, s2.sr_old) == (40.0, 20.0, 70.0, 30.0)
    assert (s3.sr, s3.spl, s3.sr_new, s3.sr_old) == (30.0, 15.0, 50.0, 25.0)
    assert (s4.sr, s4.spl, s4.sr_new, s4.sr_old) == (30.0, 15.0, 60.0, 24.0)


def test_avg_last_forgetting_matrix_by_hand():
    run = make_run()
    assert (run.avg.sr, run.avg.spl) == (37.5, 18.75)
    assert (run.last.sr, run.last.spl) == (30.0, 15.0)
    # best earlier minus final: bed 60-10, chair 40-20, plant 50-30, toilet 70-20, tv_monitor 50-40
    assert run.forgetting == pytest.approx((50 + 20 + 20 + 50 + 10) / 5)
    assert run.sr_matrix.categories == ["bed", "chair", "plant", "toilet", "tv_monitor", "sofa"]
    assert run.sr_matrix.sr[0] == [60.0, 40.0, 50.0, None, None, None]
    assert run.sr_matrix.sr[3] == [10.0, 20.0, 30.0, 20.0, 40.0, 60.0]
    single = RunResults(arch="rnn", method="finetune", split="hm3d", preset="tiny", seed=0,
                        stages=run.stages[:1]).finalize()
    assert single.forgetting is None and single.stage_order == [1]


def test_from_eval_refuses_missing_category():
    with pytest.raises(ResultsError, match="no result for chair"):
        StageResult.from_eval(1, ["bed", "chair"], ["bed", "chair"], {"bed": {"sr": 1, "spl": 1, "episodes": 1}}, 0)


def test_save_load_round_trip(tmp_path, doc):
    path = save_results(tmp_path / "run", make_run())
    assert path.name == "results.json" and json.loads(path.read_text()) == doc
    assert [p.name for p in path.parent.iterdir()] == ["results.json"]  # no temp file left behind
    loaded = load_results(path.parent)
    assert loaded.to_json() == doc and loaded.label == "cnav"


@pytest.mark.parametrize(("edit", "message"), [
    (lambda d: d.pop("avg"), r"^results: avg is missing$"),
    (lambda d: d.pop("sr_matrix"), r"^results: sr_matrix is missing$"),
    (lambda d: d["stages"][1]["per_category"]["toilet"].pop("spl"),
     r"^results: stages\[1\]\.per_category\.toilet\.spl is missing$"),
    (lambda d: d["memory"].pop("raw_replay_bytes"), r"^results: memory\.raw_replay_bytes is missing$"),
    (lambda d: d["stages"][2].update(sr=150.0), r"^results: stages\[2\]\.sr must be a percentage in \[0, 100\]"),
    (lambda d: d["avg"].update(sr=40.0), r"^results: avg\.sr = 40\.0 disagrees with its recomputation"),
    (lambda d: d["stages"][0].update(sr_old=10.0), r"^results: stages\[0\]\.sr_old = 10\.0 disagrees"),
    (lambda d: d.update(seed="0"), r"^results: seed must be an integer"),
    (lambda d: d["stages"][3].update(stage=5), r"^results: stages\[3\]\.stage must be stage_order\[3\] = 4, got 5$"),
    (lambda d: d.update(stage_order=[1, 2, 2, 4]), r"^results: stage_order must be a list of distinct stage numbers"),
])
def test_validation_names_the_bad_key(doc, edit, message):
    bad = copy.deepcopy(doc)
    edit(bad)
    with pytest.raises(ResultsError, match=message) as info:
        validate_results(bad)
    assert "\n" not in str(info.value)


def test_load_names_the_file(tmp_path, doc):
    doc.pop("forgetting")
    (tmp_path / "results.json").write_text(json.dumps(doc))
    with pytest.raises(ResultsError, match=r"forgetting is missing \(in .*results\.json\)"):
        load_results(tmp_path)
    with pytest.raises(ResultsError, match="no file"):
        load_results(tmp_path / "absent.json")


def test_save_refuses_invalid(tmp_path, doc):
    doc["last"]["spl"] = -1
    with pytest.raises(ResultsError, match=r"last\.spl"):
        save_results(tmp_path / "results.json", doc)
    assert not (tmp_path / "results.json").exists()


def _assert_png(path):
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    pixels = mpimg.imread(path)
    assert pixels.ndim == 3 and pixels.shape[0] > 50 and pixels.shape[1] > 50


def _ci(ci) -> str:
    return f"[{ci[0]:.1f}, {ci[1]:.1f}]"


def test_write_report(tmp_path):
    """Every SR / SPL of the report carries the interval results.json holds (SPL ones need per-episode records:
    this run has them)."""
    run_dir = tmp_path / "rnn__cnav__hm3d__0"
    run = make_run(per_episode=True)
    save_results(run_dir, run)
    report = write_report(run_dir)
    text = report.read_text()
    assert report == run_dir / "report.md"
    s2, bed = run.stages[1], run.stages[0].per_category["bed"]
    assert bed.sr_ci95 == [31.3, 83.2]  # Wilson, 6 of 10
    for needle in ("`rnn`", "`cnav`", "`hm3d`", "`tiny`", "1 → 2 → 3 → 4",
                   f"| Avg (mean over stages) | 37.5 {_ci(run.avg.sr_ci95)} | 18.8 {_ci(run.avg.spl_ci95)} |",
                   f"| Last (final stage) | 30.0 {_ci(run.last.sr_ci95)} | 15.0 {_ci(run.last.spl_ci95)} |",
                   "Forgetting: 30.0", "feature buffer 1.5 MiB", "raw replay 0 B", "Brackets: 95 % intervals",
                   "| Stage | Split stage | New categories | Seen | SR | SPL | SR new | SR old | Train time |",
                   f"| 2 | 2 | toilet | 4 | 40.0 {_ci(s2.sr_ci95)} | 20.0 {_ci(s2.spl_ci95)} | 70.0 "
                   f"{_ci(s2.sr_new_ci95)} | 30.0 {_ci(s2.sr_old_ci95)} | 200 s |",
                   "| Stage | bed | chair | plant | toilet | tv_monitor | sofa |",
                   "| Stage 1 | 60.0 [31.3, 83.2] | 40.0 [16.8, 68.7] | 50.0 [23.7, 76.3] | - | - | - |",
                   "sr_spl.png", "old_new.png", "sr_matrix.png", "| lr | `0.0003` |"):
        assert needle in text, needle
    assert run.last.sr_ci95 == run.stages[-1].sr_ci95  # the same draws: Last is the final stage
    for name in ("sr_spl.png", "old_new.png", "sr_matrix.png"):
        _assert_png(run_dir / name)


def test_plots_carry_the_intervals():
    """The SR band of `sr_spl.png` is the tables' interval of each stage and holds the curve (SR needs no
    per-episode records: successes are counts); error bars are distances to the stored interval's ends, zero
    where there is none."""
    from continual.intervals import Bootstrap, stage_statistic
    from continual.report import _Curve, _error_bars, _sr_band

    run = make_run(per_episode=True)
    curve = _Curve([run])
    lows, highs = _sr_band(curve, Bootstrap())
    assert all(lo <= sr <= hi for lo, sr, hi in zip(lows, curve.sr, highs, strict=True))
    assert [lows[0], highs[0]] == pytest.approx(Bootstrap().estimate([run], stage_statistic(0, "sr")).ci, abs=0.05)
    assert _sr_band(_Curve([make_run(per_episode=False)]), Bootstrap()) is not None
    err = _error_bars([50.0, float("nan"), 30.0], [[40.0, 65.0], None, None])
    assert err.tolist() == [[10.0, 0.0, 0.0], [15.0, 0.0, 0.0]]


def test_comparison_report(tmp_path):
    dirs = []
    for method, scale, ablations in (("finetune", 0.5, ()), ("cnav", 1.0, ()), ("cnav", 0.8, ("no_kd",))):
        for arch in ("rnn", "bev"):
            dirs.append(save_results(tmp_path / f"{arch}__{method}{''.join(ablations)}",
                                     make_run(method, arch, scale=scale, ablations=ablations)).parent)
    out = write_comparison_report(dirs, tmp_path / "grid")
    text = out.read_text()
    assert "## HM3D-RNN" in text and "## HM3D-Bev" in text and "### SR on old categories" in text
    new_row = next(line for line in text.splitlines() if line.startswith("| C-Nav w/o KD | 40.0 ["))  # sr_new x 0.8
    assert [c.split(" [")[0] for c in new_row.split(" | ")[1:]] == ["40.0", "56.0", "40.0", "48.0"]
    assert "### Per seed" in text and "| C-Nav w/o KD | 0 | 30.0 [" in text  # one row per run and seed
    _assert_png(tmp_path / "grid" / "sr_spl.png")
    assert (tmp_path / "grid" / "benchmark.md").exists() and (tmp_path / "grid" / "benchmark.csv").exists()


@pytest.fixture
def grid() -> list[RunResults]:
    return [make_run("cnav", "rnn", seed=0), make_run("cnav", "rnn", scale=0.8, seed=1),
            make_run("finetune", "rnn", scale=0.5), make_run("cnav", "transformer", scale=0.9),
            make_run("replay", "bev", scale=0.7), make_run("cnav", "rnn", scale=0.6, ablations=("no_kd",))]


def test_benchmark_markdown(grid):
    markdown, _ = benchmark_table(grid)
    lines = [line for line in markdown.splitlines() if line.startswith("| ")]
    header, rows = lines[0], lines[1:]
    assert header.startswith("| Method | RNN Avg SR | RNN Avg SPL | RNN Last SR | RNN Last SPL | Trans Avg SR")
    assert header.endswith("LLM Last SPL |") and len(header.split("|")) == 2 + 1 + 16
    assert [r.split("|")[1].strip() for r in rows] == ["Finetuning", "DP", "C-Nav", "C-Nav w/o KD"]
    cells = {r.split("|")[1].strip(): [c.strip() for c in r.split("|")[2:-1]] for r in rows}
    means = {label: [c.split(" ± ")[0] for c in row] for label, row in cells.items()}
    # C-Nav on rnn: mean of two seeds (scale 1.0 and 0.8): Avg SR 37.5 * 0.9, best of its column
    assert means["C-Nav"][:4] == ["**33.8**", "**16.9**", "**27.0**", "**13.5**"]
    assert means["C-Nav"][4:8] == ["**33.8**", "**16.9**", "**27.0**", "**13.5**"]  # transformer, alone
    assert means["Finetuning"][:4] == ["18.8", "9.4", "15.0", "7.5"]
    assert cells["Finetuning"][4:] == ["-"] * 12
    assert means["DP"][8:12] == ["**26.2**", "**13.1**", "**21.0**", "**10.5**"]
    assert means["C-Nav w/o KD"][:4] == ["22.5", "11.2", "18.0", "9.0"]
    # SR cells carry an interval; SPL ones only with per-episode records, which these made-up runs lack
    assert " ± " in cells["C-Nav"][0] and " ± " not in cells["C-Nav"][1]
    assert "### HM3D (tiny preset)" in markdown and "Seeds per cell: 1-2" in markdown and "± 95 % interval" in markdown


def test_benchmark_learning_order_is_its_own_row(grid):
    reordered = make_run("cnav", "rnn", scale=0.5)
    for stage, split_stage in zip(reordered.stages, (4, 3, 2, 1), strict=True):
        stage.stage = split_stage
    reordered.stage_order = [4, 3, 2, 1]
    markdown, csv_text = benchmark_table([*grid, reordered])
    labels = [line.split("|")[1].strip() for line in markdown.splitlines() if line.startswith("| ")][1:]
    assert labels == ["Finetuning", "DP", "C-Nav", "C-Nav [order 4-3-2-1]", "C-Nav w/o KD"]
    assert [r["stage_order"] for r in csv.DictReader(io.StringIO(csv_text))][3] == "4-3-2-1"


def test_benchmark_csv_and_files(tmp_path, grid):
    md_path, csv_path = write_benchmark_table(grid, tmp_path)
    rows = list(csv.DictReader(io.StringIO(csv_path.read_text())))
    assert [(r["method"], r["ablations"]) for r in rows] == [("finetune", ""), ("replay", ""), ("cnav", ""),
                                                             ("cnav", "no_kd")]
    cnav = rows[2]
    assert float(cnav["rnn_avg_sr"]) == pytest.approx(33.75) and cnav["rnn_seeds"] == "2"
    assert float(cnav["rnn_avg_sr_ci95_low"]) < 33.75 < float(cnav["rnn_avg_sr_ci95_high"])
    assert cnav["rnn_avg_spl_ci95_low"] == ""  # no per-episode SPL in these made-up runs
    assert float(cnav["transformer_last_spl"]) == pytest.approx(13.5)
    assert cnav["bev_avg_sr"] == "" and cnav["llm_seeds"] == "0"
    assert md_path.read_text().startswith("# Benchmark")
    for run in grid[:2]:
        save_results(tmp_path / "runs" / f"{run.arch}__{run.method}__{run.seed}", run)
    assert [r.seed for r in find_results(tmp_path / "runs")] == [0, 1]


def test_benchmark_refuses_empty():
    with pytest.raises(ResultsError, match="no results"):
        benchmark_table([])


def test_format_bytes():
    assert [format_bytes(n) for n in (0, 512, 1536, 3 * 1024 ** 3)] == ["0 B", "512 B", "1.5 KiB", "3.0 GiB"]


def test_soft_spl_stage_order_and_ablations(tmp_path):
    per_cat = {c: {"sr": 50.0, "spl": 20.0, "episodes": 4, "soft_spl": soft} for c, soft in (("toilet", 30.0),
                                                                                              ("sofa", 40.0))}
    stage1 = StageResult.from_eval(4, ["toilet"], ["toilet"], {"toilet": per_cat["toilet"]}, 1.0)
    stage2 = StageResult.from_eval(2, ["toilet", "sofa"], ["sofa"], per_cat, 1.0)
    assert (stage1.soft_spl, stage2.soft_spl) == (30.0, 35.0)
    run = RunResults(arch="bev", method="cnav", split="hm3d", preset="tiny", seed=1, stages=[stage1, stage2],
                     ablations=["no_fr", "uniform"], stage_order=[4, 2])
    save_results(tmp_path, run)
    assert load_results(tmp_path).stages[1].per_category["sofa"].soft_spl == 40.0
    text = write_report(tmp_path).read_text()
    assert "# C-Nav w/o FP (Uniform) [order 4-2]" in text and "`4 → 2`" in text and "| Soft SPL |" in text
    assert "| 2 | 2 | sofa | 2 | 50.0 [" in text  # position 2, split stage 2
    row = next(line for line in text.splitlines() if line.startswith("| 2 | 2 | sofa | 2 |"))
    assert [c.split(" [")[0] for c in row.split(" | ")[4:9]] == ["50.0", "20.0", "35.0", "50.0", "50.0"]
    assert "| 1 | 4 | toilet | 1 |" in text


def test_runner_style_records(tmp_path):
    """Stage dicts with further keys and a memory dict (as the stage runner passes them) round-trip."""
    stages = [dict(s.to_json(), train_steps=60, train_loss=0.5) for s in make_run().stages]
    run = RunResults(arch="rnn", method="lwf", split="hm3d", preset="tiny", seed=0,
                     stages=[StageResult.from_json(s) for s in stages],
                     memory={"buffer_bytes": 0, "raw_replay_bytes": 2048, "model_bytes": 4096},
                     hyperparameters={"epochs": 2, "constants": {"paper": {"inflection_gamma": 3.48}}}).finalize()
    assert run.stage_order == [1, 2, 3, 4]
    doc = json.loads(save_results(tmp_path, run).read_text())
    assert doc["stages"][2]["train_steps"] == 60 and doc["memory"]["model_bytes"] == 4096
    assert load_results(tmp_path).stages[0].extra == {"train_steps": 60, "train_loss": 0.5}
    text = write_report(tmp_path).read_text()
    assert "model copies 4.0 KiB" in text and "| constants.paper.inflection_gamma | `3.48` |" in text
    run.hyperparameters["out"] = tmp_path
    with pytest.raises(ResultsError, match="not JSON-serialisable"):
        save_results(tmp_path / "other", run)


def test_quality_bars_verdicts_and_numbers():
    """The issue-6 bars from made-up runs with per-episode records on the same episodes (20 per category): each
    verdict follows the interval of its difference, missing runs say so."""
    from continual.intervals import FAILS, HOLDS, NOT_MEASURED, UNDECIDED
    from continual.quality_bars import continual_bars, episode_points, format_bars

    def run(method, **kw):
        return make_run(method, per_episode=True, episodes=20, **kw)

    finetune = run("finetune", scale=0.5)  # stage-1 SR 25.0, old SR after stage 2 15.0: 12.5 - 15 is noise
    cnav = run("cnav")  # old SR after stage 4 24.0
    cnav.memory = Memory(buffer_bytes=1_000, raw_replay_bytes=60_000)
    old_at_4 = {(3, c): (sr + 20, spl + 10) for c, (sr, spl) in STAGES[3].items() if c != "sofa"}
    replay = run("replay", cells=old_at_4)  # old 44.0 after stage 4 on the same episodes: clearly above cnav
    no_kd = run("cnav", ablations=("no_kd",), scale=0.5)  # Avg SR 18.75 vs 37.5
    uniform = run("cnav", ablations=("uniform",))  # the same outcomes: the difference is exactly 0
    bars = {b.claim.split(" (")[0].split(":")[0]: b for b in continual_bars([finetune, cnav, replay, no_kd, uniform],
                                                                            "rnn")}
    forgets = bars["finetune forgets"]
    assert forgets.status == UNDECIDED and forgets.difference.low < 0 < forgets.difference.high
    assert "stage-1 SR 25.0, old SR after stage 2 15.0; difference -2.5 [" in forgets.numbers
    margin = bars["cnav old SR at the last stage >= finetune's + 15"]  # 24.0 vs 12.0 + 15
    assert margin.difference.value == pytest.approx(-3.0) and margin.status == UNDECIDED
    beats_replay = bars["cnav old SR at the last stage >= replay's"]
    assert beats_replay.status == FAILS and beats_replay.difference.high < 0
    assert "24.0 vs 44.0 after stage 4" in beats_replay.numbers
    assert bars["cnav buffer <= 1/50 of raw replay for the same p"].status == HOLDS
    assert bars["no_kd lowers Avg SR"].status == HOLDS and bars["no_kd lowers Avg SR"].difference.low > 0
    assert bars["no_fr lowers Avg SR"].status == NOT_MEASURED
    lof = bars["lof sampling"]
    assert lof.status == UNDECIDED and lof.difference.ci == [0.0, 0.0]  # paired: identical outcomes cancel
    assert episode_points(cnav, 3) == 100.0 / (20 * 5)  # 20 episodes per category, 5 old categories
    forgetting = run("finetune", cells={(1, c): (0.0, 0.0) for c in ("bed", "chair", "plant")})
    assert continual_bars([forgetting], "rnn")[0].status == HOLDS  # stage-1 SR 50.0, then 0.0 on the old ones
    assert all(b.status == NOT_MEASURED for b in continual_bars([], "rnn"))
    assert format_bars([cnav]).startswith("Quality bars (rnn; difference = ")

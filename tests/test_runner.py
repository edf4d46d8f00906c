"""The stage runner end to end on the tiny preset: a valid results.json, resume at the right stage, refusals."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest
import torch

from cnav_sapien.fileio import file_sha256
from continual.results import load_results
from continual.runner import RunConfig, RunError, prepare_run_dir, run_stages, validate


def _cfg(tmp_path, **kw) -> RunConfig:
    base = dict(arch="transformer", method="cnav", split="hm3d", preset="tiny", out=str(tmp_path / "runs"),
                max_train_steps=2, eval_episodes_per_category=1, eval_max_steps=25)
    base.update(kw)
    return RunConfig(**base)


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("run")
    cfg = _cfg(tmp)
    results = run_stages(cfg, progress=False)
    return cfg, tmp, results


def test_tiny_run_writes_valid_results(finished_run):
    cfg, _, results = finished_run
    run_dir = tmp_run_dir(cfg)
    loaded = load_results(run_dir / "results.json")  # validates the contract
    assert [s.stage for s in loaded.stages] == [1, 2, 3, 4]
    assert results["stages"][0]["categories"] == ["bed", "chair", "plant"]
    assert results["stages"][3]["new_categories"] == ["sofa"]
    assert set(results["stages"][3]["per_category"]) == {"bed", "chair", "plant", "toilet", "tv_monitor", "sofa"}
    assert results["memory"]["buffer_bytes"] > 0 and results["memory"]["raw_replay_bytes"] > 0
    assert all(0 <= s["soft_spl"] <= 100 for s in results["stages"])  # soft SPL kept beside SR / SPL
    assert all("soft_spl" in c for c in results["stages"][3]["per_category"].values())
    assert (run_dir / "report.md").exists() and (run_dir / "sr_spl.png").exists()
    terms = [s["train_terms"] for s in results["stages"]]  # what each stage's objective was made of
    assert "bc_loss" in terms[0] and "fr_loss" not in terms[0] and {"kd_loss", "fr_loss"} <= set(terms[1])
    assert terms[1]["loss"] >= terms[1]["bc_loss"]
    # where each stage's time went: data, training, evaluation (its workers' phases add up to its steps)
    for k, stage in enumerate(results["stages"], start=1):
        timing = stage["timing_s"]
        assert timing["eval_s"] > 0 and timing["train_s"] > 0 and timing["data_s"] >= 0
        played = json.loads((run_dir / f"stage_{k}" / "evaluation.json").read_text())["episodes"]
        assert timing["eval_phases_s"]["steps"] == sum(e["steps"] for e in played) > 0
    assert "## Where the time went" in (run_dir / "report.md").read_text()


def test_final_loss_terms_average_the_tail_of_the_log():
    from continual.runner import final_loss_terms

    history = [{"step": i, "bc_loss": float(i), "loss": float(i), "lr": 0.1} for i in range(1, 21)]
    history[-1]["fr_loss"] = 4.0
    assert final_loss_terms(history) == {"bc_loss": 19.5, "loss": 19.5, "fr_loss": 4.0}
    assert final_loss_terms([]) == {}


def test_resume_continues_at_first_unfinished_stage(finished_run, capsys):
    """A run killed during stage 3 redoes stages 3 and 4 only, and trains them to the same weights as the
    uninterrupted run (each later stage seeds torch itself: `stage_seed`)."""
    from agents.bc import load_policy

    cfg, _, results = finished_run
    run_dir = tmp_run_dir(cfg)
    kept = (run_dir / "stage_2" / "policy.pt").stat().st_mtime_ns
    uninterrupted = {k: load_policy(run_dir / f"stage_{k}" / "policy.pt").state_dict() for k in (3, 4)}
    (run_dir / "stage_3" / "done.json").unlink()  # as if killed during stage 3
    (run_dir / "results.json").unlink()
    again = run_stages(cfg, progress=False)
    out = capsys.readouterr().out
    assert "stage 1 (1: bed, chair, plant) already done" in out and "stage 2 (2: toilet) already done" in out
    assert "stage 3 (3: tv_monitor) already done" not in out
    assert (run_dir / "stage_2" / "policy.pt").stat().st_mtime_ns == kept
    assert [s["stage"] for s in again["stages"]] == [1, 2, 3, 4]
    assert again["stages"][:2] == results["stages"][:2]
    for k, weights in uninterrupted.items():
        resumed = load_policy(run_dir / f"stage_{k}" / "policy.pt").state_dict()
        assert resumed.keys() == weights.keys() and all(torch.equal(resumed[n], weights[n]) for n in weights), k


def test_resume_with_other_configuration_is_refused(finished_run):
    cfg, tmp, _ = finished_run
    other = _cfg(tmp, max_train_steps=3)
    with pytest.raises(RunError, match="belongs to another configuration"):
        run_stages(other, progress=False)


def test_sampled_decoding_is_part_of_the_identity_and_greedy_leaves_none(finished_run):
    """A folder written before the decoding option (greedy) still resumes; a sampled run is another one."""
    cfg, tmp, _ = finished_run
    assert "decoding" not in cfg.identity() and "temperature" not in cfg.identity()
    sampled = _cfg(tmp, decoding="sample", temperature=0.5)
    assert sampled.identity()["decoding"] == "sample" and sampled.identity()["temperature"] == 0.5
    with pytest.raises(RunError, match=r"belongs to another configuration \(differs in: decoding, temperature\)"):
        run_stages(sampled, progress=False)
    assert "stop_threshold" not in cfg.identity()
    with pytest.raises(RunError, match=r"belongs to another configuration \(differs in: stop_threshold\)"):
        run_stages(_cfg(tmp, stop_threshold=0.5), progress=False)
    assert "demo_expert" not in cfg.identity() and "length_buckets" not in cfg.identity()  # likewise
    with pytest.raises(RunError, match=r"belongs to another configuration \(differs in: demo_expert\)"):
        run_stages(_cfg(tmp, demo_expert="search"), progress=False)


def test_resume_with_other_backbones_is_refused(finished_run):
    """The identity says `backbones: null` (the default); the recorded backbone id catches changed weights."""
    from agents.pretrain import default_backbones

    cfg, _, _ = finished_run
    config_path = tmp_run_dir(cfg) / "config.json"
    saved = config_path.read_text()
    stored = json.loads(saved)
    kind = default_backbones().kind
    assert stored["backbones_id"].startswith(f"{kind}-")
    try:
        config_path.write_text(json.dumps({**stored, "backbones_id": f"{kind}-000000000000"}))
        with pytest.raises(RunError, match=f"was trained with backbones {kind}-000000000000, not {kind}-"):
            run_stages(cfg, progress=False)
    finally:
        config_path.write_text(saved)


@pytest.mark.parametrize("kw, message", [
    (dict(arch="rnnn"), "unknown arch 'rnnn'"),
    (dict(method="ewc"), "unknown method 'ewc'"),
    (dict(ablations=("no_xx",)), "unknown ablation"),
    (dict(method="finetune", ablations=("no_kd",)), "only apply to method 'cnav'"),
    (dict(split="hm4d"), "unknown split 'hm4d'"),
    (dict(stage_order=(1, 2, 2, 4)), "not a permutation"),
    (dict(arch="rnn", method="lora"), "rnn"),
    (dict(demo_noise=1.0), "demo_noise must be in"),
    (dict(decoding="beam"), "decoding must be one of greedy, sample"),
    (dict(decoding="sample", temperature=0.0), "temperature must be > 0"),
    (dict(stop_threshold=1.0), r"stop threshold must be in \[0, 1\)"),
    (dict(demo_expert="oracle"), "unknown demo_expert 'oracle'"),
    (dict(length_buckets=-1), "length_buckets must be an integer >= 0"),
    (dict(policy_overrides={"progress_loss": -1.0}), "progress_loss must be >= 0"),
    (dict(policy_overrides={"dropout_rate": 0.1}), "unknown policy config keys"),
])
def test_bad_configuration_is_one_clear_error(tmp_path, kw, message):
    with pytest.raises(ValueError, match=message):
        validate(_cfg(tmp_path, **kw))


def test_demo_noise_defaults_to_the_presets(tmp_path):
    """No --demo-noise: the preset's DART noise (small 0.2, tiny 0), recorded in the run's identity."""
    assert validate(_cfg(tmp_path, preset="small")).demo_noise == 0.2
    assert validate(_cfg(tmp_path, preset="tiny")).demo_noise == 0.0
    assert validate(_cfg(tmp_path, preset="small", demo_noise=0.0)).identity()["demo_noise"] == 0.0


def tmp_run_dir(cfg: RunConfig):
    from pathlib import Path

    return Path(cfg.out) / cfg.name()


def test_config_json_records_identity(finished_run):
    cfg, _, _ = finished_run
    stored = json.loads((tmp_run_dir(cfg) / "config.json").read_text())
    assert stored["identity"]["arch"] == "transformer" and stored["constants"]["paper"]["lambda_kd"] == 5.0


def test_config_and_each_finished_stage_record_the_libraries(finished_run):
    """config.json records the environment the run started on, each stage's done.json the one that trained it
    (a resumed run's stages may come from different machines)."""
    import importlib.metadata

    cfg, _, _ = finished_run
    run_dir = tmp_run_dir(cfg)
    records = [json.loads((run_dir / "config.json").read_text())["environment"]]
    records += [json.loads((run_dir / f"stage_{k}" / "done.json").read_text())["environment"] for k in (1, 2, 3, 4)]
    for record in records:
        assert record["packages"]["torch"] == importlib.metadata.version("torch")
        assert record["packages"]["mani-skill"] == importlib.metadata.version("mani-skill")
        assert record["cpus"] >= 1 and record["python"].count(".") == 2


def test_benchmark_method_entries_carry_ablations():
    from continual.benchmark import parse_method

    assert parse_method("cnav") == ("cnav", ())
    assert parse_method("cnav:no_kd,uniform") == ("cnav", ("no_kd", "uniform"))


def test_benchmark_shares_the_first_stage_per_arch_and_seed(tmp_path):
    from continual.benchmark import _share_first_stages

    configs = [_cfg(tmp_path, arch=a, method=m, seed=s) for a in ("rnn", "bev") for s in (0, 1)
               for m in ("finetune", "cnav", "replay")]
    sources, adopters = _share_first_stages(configs)
    assert [(c.arch, c.seed, c.method) for c in sources] == [("rnn", 0, "finetune"), ("rnn", 1, "finetune"),
                                                              ("bev", 0, "finetune"), ("bev", 1, "finetune")]
    assert len(adopters) == 8 and all(c.method != "finetune" for c in adopters)
    assert {c.first_stage_from for c in adopters if (c.arch, c.seed) == ("bev", 1)} == {
        str(tmp_path / "runs" / "bev__finetune__hm3d__tiny__1")}


def test_grid_fills_a_stage_1_checkpoint_per_seed_and_shares_its_evaluation(tmp_path):
    """`first_stage_policy` of a grid is a template: each run gets its seed's (and arch's) checkpoint; with
    share_first_stage the others adopt the first method's stage 1 and keep the checkpoint in their identity;
    a missing checkpoint or an unknown placeholder is one line before anything runs."""
    from continual.benchmark import GridError, _share_first_stages, grid_configs

    for seed in (0, 1):
        (tmp_path / f"s{seed}.pt").write_bytes(f"checkpoint of seed {seed}".encode())
    base = _cfg(tmp_path)
    configs = grid_configs(["bev"], ["finetune", "replay"], preset="tiny", seeds=[0, 1], out=base.out, base=base,
                           first_stage_policy=str(tmp_path / "s{seed}.pt"))
    assert [(c.method, c.seed, Path(c.first_stage_policy).name) for c in configs] == [
        ("finetune", 0, "s0.pt"), ("finetune", 1, "s1.pt"), ("replay", 0, "s0.pt"), ("replay", 1, "s1.pt")]
    assert configs[0].identity()["first_stage_policy_sha256"] != configs[1].identity()["first_stage_policy_sha256"]
    sources, adopters = _share_first_stages(configs)
    assert [c.method for c in sources] == ["finetune", "finetune"]
    for adopter in adopters:  # adopts its seed's finetune run, which started from the same checkpoint
        assert adopter.first_stage_from == str(Path(base.out) / f"bev__finetune__hm3d__tiny__{adopter.seed}__s1policy")
        assert adopter.first_stage_policy == str(tmp_path / f"s{adopter.seed}.pt")
        validate(adopter)  # both together are one run's stage 1, taken from the other
    plain = grid_configs(["bev"], ["finetune"], preset="tiny", seeds=[0], out=base.out, base=base)
    assert plain[0].first_stage_policy is None and not plain[0].name().endswith("__s1policy")
    with pytest.raises(RunError, match="no such checkpoint file"):
        grid_configs(["bev"], ["finetune"], preset="tiny", seeds=[2], base=base,
                     first_stage_policy=str(tmp_path / "s{seed}.pt"))
    with pytest.raises(GridError, match=r"only \{arch\} and \{seed\}"):
        grid_configs(["bev"], ["finetune"], preset="tiny", seeds=[0], base=base,
                     first_stage_policy=str(tmp_path / "s{round}.pt"))


def test_grid_fills_a_stage_1_source_folder_per_seed(tmp_path):
    """`first_stage_from` of a grid is a template like `first_stage_policy` (e.g. the committed runs of another
    method, one per seed); not together with share_first_stage, and an unknown placeholder is one line."""
    from continual.benchmark import GridError, grid_configs, run_benchmark

    for seed in (0, 1):
        (tmp_path / f"s{seed}.pt").write_bytes(f"checkpoint of seed {seed}".encode())
    base = _cfg(tmp_path)
    committed = str(tmp_path / "benchmarks" / "bev__replay__hm3d__tiny__{seed}__s1policy")
    configs = grid_configs(["bev"], ["cnav"], preset="tiny", seeds=[0, 1], out=base.out, base=base,
                           first_stage_policy=str(tmp_path / "s{seed}.pt"), first_stage_from=committed)
    assert [c.first_stage_from for c in configs] == [committed.format(seed=s) for s in (0, 1)]
    with pytest.raises(GridError, match="first_stage_from .*only \\{arch\\} and \\{seed\\}"):
        grid_configs(["bev"], ["cnav"], preset="tiny", seeds=[0], base=base, first_stage_from="runs/{stage}")
    with pytest.raises(GridError, match="--share-first-stage or --first-stage-from, not both"):
        run_benchmark(["bev"], ["cnav"], preset="tiny", out=base.out, base=base, share_first_stage=True,
                      first_stage_from=committed)
    with pytest.raises(RunError, match="not a run folder with a finished stage 1"):  # before any collection
        run_stages(_cfg(tmp_path, method="cnav", first_stage_from=str(tmp_path / "missing")), progress=False)


def test_benchmark_refuses_a_bad_entry_before_running(tmp_path):
    from continual.benchmark import run_benchmark

    with pytest.raises(ValueError, match="unknown ablation"):
        run_benchmark(["rnn"], ["cnav:no_xx"], preset="tiny", out=str(tmp_path))
    with pytest.raises(ValueError, match="only apply to method 'cnav'"):
        run_benchmark(["rnn"], ["finetune:no_kd"], preset="tiny", out=str(tmp_path))
    assert not any(tmp_path.iterdir())  # nothing was started


def test_benchmark_grid_over_a_finished_run_resumes_and_tabulates(finished_run):
    """run_benchmark checks every folder first without writing, then resumes: a finished run is only tabulated
    (a config written by the check, without the backbone id, used to make the run refuse its own folder)."""
    from dataclasses import replace

    from continual.benchmark import run_benchmark

    cfg, _, results = finished_run
    base = replace(cfg, ablations=())
    out_dir = run_benchmark([cfg.arch], [cfg.method], split=cfg.split, preset=cfg.preset, out=cfg.out, base=base)
    table = (out_dir / "benchmark.md").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| C-Nav |"))
    assert f"{results['avg']['sr']:.1f}" in row and (out_dir / "benchmark.csv").exists()


def test_benchmark_grid_skips_committed_runs_and_tabulates_them_from_there(finished_run, tmp_path):
    """`committed`: a grid on a machine whose runs/ is gone skips the runs committed by scripts/commit_run.py
    (nothing is run or written in out) and tabulates them from the committed folder; a committed folder of
    another configuration under the run's name is one line before anything runs."""
    from dataclasses import replace

    from continual.benchmark import run_benchmark
    from continual.benchmark_commit import commit_run

    cfg, _, results = finished_run
    dest = commit_run(Path(cfg.out) / cfg.name(), tmp_path / "benchmarks", command="python scripts/run_stages.py")
    empty = tmp_path / "fresh_runs"
    base = replace(cfg, ablations=(), out=str(empty))
    out_dir = run_benchmark([cfg.arch], [cfg.method], split=cfg.split, preset=cfg.preset, out=str(empty),
                            base=base, committed=dest.parent)
    assert sorted(p.name for p in empty.iterdir()) == [out_dir.name]  # only the table: no run folder
    row = next(line for line in (out_dir / "benchmark.md").read_text().splitlines() if line.startswith("| C-Nav |"))
    assert f"{results['avg']['sr']:.1f}" in row
    with pytest.raises(RunError, match="belongs to another configuration"):
        run_benchmark([cfg.arch], [cfg.method], split=cfg.split, preset=cfg.preset, out=str(empty),
                      base=replace(base, eval_max_steps=30), committed=dest.parent)


def test_a_committed_first_stage_source_serves_its_seed_and_is_not_run_again(tmp_path):
    from continual.benchmark import _share_first_stages

    configs = [_cfg(tmp_path, arch="bev", method=m, seed=s) for m in ("finetune", "replay", "cnav") for s in (0, 1)]
    committed = {"bev__finetune__hm3d__tiny__0": tmp_path / "benchmarks" / "bev__finetune__hm3d__tiny__0"}
    sources, adopters = _share_first_stages(configs, committed)
    assert [(c.method, c.seed) for c in sources] == [("finetune", 1)]
    assert {c.seed: c.first_stage_from for c in adopters} == {
        0: str(committed["bev__finetune__hm3d__tiny__0"]), 1: str(tmp_path / "runs" / "bev__finetune__hm3d__tiny__1")}


def test_a_run_adopts_the_first_stage_of_another_method(finished_run, tmp_path):
    """`first_stage_from`: stage 1 is taken (policy, result) from a finished run of another method and only the
    strategy's after_stage runs; a source of another configuration is refused in one line."""
    from agents.feature_cache import backbone_id
    from agents.training import load_backbones_for, stage_features
    from continual.runner import adopt_first_stage
    from continual.strategies import make_strategy

    cfg, _, results = finished_run
    source = tmp_run_dir(cfg)
    replay_cfg = validate(_cfg(tmp_path, method="replay", first_stage_from=str(source)))
    assert replay_cfg.identity() == validate(_cfg(tmp_path, method="replay")).identity()  # provenance, not identity
    backbones = load_backbones_for(replay_cfg)
    data = stage_features(replay_cfg, 1, backbones)
    strategy = make_strategy("replay", arch=cfg.arch, per_category=2)
    stage_dir = tmp_path / "stage_1"
    policy, result = adopt_first_stage(replay_cfg, source, strategy, data, stage_dir, backbone_id(backbones),
                                       data_seconds=12.5)
    assert {k: v for k, v in result.items() if k != "timing_s"} == {
        k: v for k, v in results["stages"][0].items() if k != "timing_s"}
    # the time this run spent on the stage: its demonstrations, no training, no evaluation (the source's)
    assert result["timing_s"] == {"data_s": 12.5, "train_s": 0.0, "eval_s": 0.0, "eval_workers": 1,
                                  "eval_phases_s": {}}
    assert results["stages"][0]["timing_s"]["eval_s"] > 0
    source_state = torch.load(source / "stage_1" / "policy.pt", weights_only=False)["state_dict"]
    assert all(torch.equal(v, policy.state_dict()[k]) for k, v in source_state.items())
    assert strategy.completed == [0] and strategy.memory_bytes() > 0  # replay's own memory was filled here
    assert json.loads((stage_dir / "done.json").read_text())["adopted_from"] == str(source)
    from continual.runner import _first_stage_provenance

    assert _first_stage_provenance(tmp_path) == {"first_stage_adopted_from": str(source)}  # into results.json
    assert _first_stage_provenance(source) == {} and "first_stage_adopted_from" not in results["hyperparameters"]
    other = validate(_cfg(tmp_path, method="replay", max_train_steps=3))
    with pytest.raises(RunError, match="belongs to another configuration .*max_train_steps"):
        adopt_first_stage(other, source, make_strategy("replay", arch=cfg.arch), data, tmp_path / "x",
                          backbone_id(backbones))
    with pytest.raises(RunError, match="not a run folder with a finished stage 1"):
        adopt_first_stage(replay_cfg, tmp_path / "nothing", strategy, data, tmp_path / "y", backbone_id(backbones))


def test_a_run_starts_from_a_given_first_stage_policy(finished_run, tmp_path):
    """`first_stage_policy`: stage 1 is the checkpoint itself (no training; evaluated like a trained stage, so
    the same policy gets the same stage-1 result), later stages train from it; the path is identity; a
    checkpoint of another policy config or arch is refused in one line; another method with the same checkpoint
    adopts this run's stage 1, a run with another checkpoint or none may not."""
    from agents.bc import load_policy

    cfg, _, results = finished_run
    checkpoint = tmp_run_dir(cfg) / "stage_1" / "policy.pt"
    start_cfg = _cfg(tmp_path, first_stage_policy=str(checkpoint), max_train_steps=1)
    assert start_cfg.name().endswith("__s1policy")
    assert start_cfg.identity()["first_stage_policy_sha256"] == file_sha256(checkpoint, 16)
    moved = tmp_path / "moved.pt"
    shutil.copy(checkpoint, moved)  # the identity is the checkpoint's content: a copy elsewhere is the same run
    assert _cfg(tmp_path, first_stage_policy=str(moved), max_train_steps=1).identity() == start_cfg.identity()
    assert "first_stage_policy" not in _cfg(tmp_path).identity()  # older folders keep their identity
    started = run_stages(start_cfg, progress=False)
    first = started["stages"][0]
    assert first["train_steps"] == 0 and first["sr"] == results["stages"][0]["sr"]
    assert first["per_category"] == results["stages"][0]["per_category"]
    run_dir = tmp_path / "runs" / start_cfg.name()
    assert json.loads((run_dir / "stage_1" / "done.json").read_text())["first_stage_policy"] == str(checkpoint)
    stage_1 = load_policy(run_dir / "stage_1" / "policy.pt").state_dict()
    source = load_policy(checkpoint).state_dict()
    assert all(torch.equal(v, stage_1[k]) for k, v in source.items())
    assert started["stages"][1]["train_steps"] >= 1 and len(started["stages"]) == 4
    with pytest.raises(RunError, match="another policy config .*goal_cues"):
        run_stages(_cfg(tmp_path, first_stage_policy=str(checkpoint), policy_overrides={"goal_cues": True}),
                   progress=False)
    with pytest.raises(ValueError, match="holds arch 'transformer', not 'rnn'"):
        run_stages(_cfg(tmp_path, arch="rnn", first_stage_policy=str(checkpoint)), progress=False)
    # a second method with the same checkpoint adopts this run's stage 1 (evaluated once); a run without the
    # checkpoint, or with another one, may not
    from agents.feature_cache import backbone_id
    from agents.training import load_backbones_for, stage_features
    from continual.runner import adopt_first_stage
    from continual.strategies import make_strategy

    replay_cfg = validate(_cfg(tmp_path, method="replay", first_stage_policy=str(moved), max_train_steps=1,
                               first_stage_from=str(run_dir)))
    backbones = load_backbones_for(replay_cfg)
    data = stage_features(replay_cfg, 1, backbones)
    _, adopted = adopt_first_stage(replay_cfg, run_dir, make_strategy("replay", arch=cfg.arch), data,
                                   tmp_path / "adopter", backbone_id(backbones))
    assert adopted.pop("timing_s")["eval_s"] == 0.0 and adopted == {k: v for k, v in first.items() if k != "timing_s"}
    # a committed copy of the run (no policy, no strategy, no per-stage result) serves a run given the same
    # checkpoint: its hooks run on the checkpoint, the evaluation is the source's; without the checkpoint a
    # committed folder cannot serve (it holds no policy)
    from agents.bc import load_policy as load
    from continual.benchmark_commit import commit_run

    committed = commit_run(run_dir, tmp_path / "benchmarks", command="run_stages.py ...")
    assert not (committed / "stage_1" / "policy.pt").exists() and not (committed / "stage_1" / "result.json").exists()
    cnav_cfg = validate(_cfg(tmp_path, method="cnav", first_stage_policy=str(moved), max_train_steps=1))
    cnav = make_strategy("cnav", arch=cfg.arch)
    given = load(moved)
    policy, from_committed = adopt_first_stage(cnav_cfg, committed, cnav, data, tmp_path / "from_committed",
                                               backbone_id(backbones), given_policy=given)
    assert policy is given and len(cnav.buffer) > 0  # cnav's stage-1 hook filled its feature buffer
    assert from_committed["sr"] == first["sr"] and from_committed["per_category"] == first["per_category"]
    assert json.loads((tmp_path / "from_committed" / "evaluation.json").read_text()) == json.loads(
        (run_dir / "stage_1" / "evaluation.json").read_text())
    with pytest.raises(RunError, match="cannot read its stage-1 strategy"):
        adopt_first_stage(replay_cfg, committed, make_strategy("replay", arch=cfg.arch), data,
                          tmp_path / "no_policy", backbone_id(backbones))
    for other in (None, str(tmp_run_dir(cfg) / "stage_2" / "policy.pt")):
        other_cfg = validate(_cfg(tmp_path, method="replay", first_stage_policy=other, max_train_steps=1))
        with pytest.raises(RunError, match="another configuration .*first_stage_policy_sha256"):
            adopt_first_stage(other_cfg, run_dir, make_strategy("replay", arch=cfg.arch), data,
                              tmp_path / "refused", backbone_id(backbones))
    with pytest.raises(RunError, match="no such checkpoint file"):
        validate(_cfg(tmp_path, first_stage_policy=str(tmp_path / "missing.pt")))
    torch.save({"not": "a policy"}, moved)  # replaced in place: the run folder refuses it in one line
    with pytest.raises(RunError, match="another configuration .*first_stage_policy_sha256"):
        prepare_run_dir(_cfg(tmp_path, first_stage_policy=str(moved), max_train_steps=1), create=False)


def test_only_methods_that_keep_data_load_a_given_first_stage_s_demonstrations(finished_run, tmp_path, monkeypatch):
    """A method that keeps no data (finetune, LwF, merge, LoRA) started from a given stage-1 checkpoint never
    asks for stage 1's demonstrations (on a fresh machine that is a collection and an encoding nobody reads);
    replay and cnav keep them (cnav:no_fr keeps no buffer), joint trains on them later: those load every stage."""
    import continual.runner as runner
    from continual.strategies import make_strategy

    keeps = {m: make_strategy(m, arch="transformer").needs_untrained_stage_data()
             for m in ("finetune", "lwf", "merge", "lora", "replay", "cnav", "joint")}
    assert keeps == {"finetune": False, "lwf": False, "merge": False, "lora": False,
                     "replay": True, "cnav": True, "joint": True}
    ablated = {a: make_strategy("cnav", ablations=a, arch="transformer").needs_untrained_stage_data()
               for a in ("no_kd", "no_fr", "uniform")}
    assert ablated == {"no_kd": True, "no_fr": False, "uniform": True}  # no_fr keeps no buffer
    # a resumed run loads a stage it finished only for the methods that read it again: joint trains on it,
    # replay's checkpoint names its trajectories; cnav's buffer is in its checkpoint
    again = {m: make_strategy(m, arch="transformer").needs_finished_stage_data()
             for m in ("finetune", "lwf", "merge", "lora", "replay", "cnav", "joint")}
    assert again == {"finetune": False, "lwf": False, "merge": False, "lora": False,
                     "replay": True, "cnav": False, "joint": True}
    cfg, _, results = finished_run
    checkpoint = tmp_run_dir(cfg) / "stage_1" / "policy.pt"
    asked: list[int] = []
    real = runner.stage_features
    monkeypatch.setattr(runner, "stage_features", lambda c, stage, b: asked.append(stage) or real(c, stage, b))
    run = runner.run_stages(_cfg(tmp_path, method="finetune", first_stage_policy=str(checkpoint),
                                 max_train_steps=1), progress=False)
    assert asked == [2, 3, 4]
    assert run["stages"][0]["sr"] == results["stages"][0]["sr"] and len(run["stages"]) == 4
    assert run["memory"]["raw_replay_bytes"] > 0  # the reference over the stages it loaded (2-4)
    # resumed after its last stage (every done.json there), the run loads no stage's demonstrations: finetune
    # continues from checkpoints, and the summaries in done.json give the same raw-replay reference
    asked.clear()
    resumed = runner.run_stages(_cfg(tmp_path, method="finetune", first_stage_policy=str(checkpoint),
                                     max_train_steps=1), progress=False)
    assert asked == []
    assert resumed["stages"] == run["stages"] and resumed["memory"] == run["memory"]


def test_a_second_run_waits_for_the_feature_encoder_then_loads_its_cache(finished_run, capsys):
    """Encoding a stage holds an flock on the backbone's feature folder: a second run needing the same stage
    says it waits, blocks while the folder is held, then loads the finished cache (no second encoding)."""
    import threading
    import time

    from agents.feature_cache import backbone_id
    from agents.training import feature_cache_dir, load_backbones_for, stage_features
    from cnav_sapien.fileio import directory_lock

    cfg, _, _ = finished_run
    backbones = load_backbones_for(cfg)
    cache_dir = feature_cache_dir(cfg, 1, backbone_id(backbones))
    built = (cache_dir / "index.json").stat().st_mtime_ns
    loaded = []
    second = threading.Thread(target=lambda: loaded.append(stage_features(cfg, 1, backbones)))
    with directory_lock(cache_dir.parent):
        second.start()
        deadline = time.time() + 30
        while "waiting for another process encoding features" not in capsys.readouterr().err:
            assert time.time() < deadline, "the second run did not wait for the held folder"
            time.sleep(0.05)
        time.sleep(0.3)
        assert second.is_alive() and not loaded
    second.join(timeout=60)
    assert loaded and len(loaded[0].cache) > 0
    assert (cache_dir / "index.json").stat().st_mtime_ns == built  # loaded, not encoded again


def test_an_unfinished_run_committed_as_progress_resumes_on_a_fresh_machine(finished_run, tmp_path, capsys,
                                                                            monkeypatch):
    """A run stopped after stage 3 (its machine gone) is committed as progress (`commit_run.py --in-progress`):
    every finished stage's records, the last one's checkpoint and stage 1's (trained here: the grid's other
    methods adopt it), no other. The grid with `committed` on a machine whose runs/ is empty restores it,
    resumes at stage 4 without loading the demonstrations of stages 1-3 (cnav continues from its checkpoint;
    their summaries in done.json give the memory report) and trains it to the uninterrupted run's weights and
    memory report; committing the finished run then removes the progress folder."""
    from dataclasses import replace

    import continual.runner as runner
    from agents.bc import load_policy
    from continual.benchmark import run_benchmark
    from continual.benchmark_commit import commit_run
    from continual.progress_commit import ProgressError, commit_progress

    cfg, _, _ = finished_run
    run_dir = tmp_run_dir(cfg)
    uninterrupted = load_policy(run_dir / "stage_4" / "policy.pt").state_dict()
    half = tmp_path / "old_machine" / cfg.name()
    shutil.copytree(run_dir, half)
    shutil.rmtree(half / "stage_4")
    (half / "results.json").unlink()
    benchmarks = tmp_path / "benchmarks"
    with pytest.raises(ProgressError, match="finished all 4 stages"):
        commit_progress(run_dir, benchmarks, command="x")
    saved = commit_progress(half, benchmarks, command="python scripts/run_benchmark.py --committed ...")
    assert saved == benchmarks / "in-progress" / "hm3d-tiny" / cfg.name()
    assert all((saved / f"stage_{k}" / "policy.pt").is_file() and (saved / f"stage_{k}" / "strategy" / "state.pt")
               .is_file() for k in (1, 3))
    assert not (saved / "stage_2" / "policy.pt").exists() and (saved / "stage_2" / "evaluation.json").is_file()
    assert not (saved / "stage_4").exists() and (saved / "command.txt").read_text().startswith("python")

    fresh = tmp_path / "new_machine"
    base = replace(cfg, ablations=(), out=str(fresh))
    asked: list[int] = []
    real = runner.stage_features
    monkeypatch.setattr(runner, "stage_features", lambda c, stage, b: asked.append(stage) or real(c, stage, b))
    run_benchmark([cfg.arch], [cfg.method], split=cfg.split, preset=cfg.preset, out=str(fresh), base=base,
                  committed=benchmarks / "hm3d-tiny")
    out = capsys.readouterr().out
    assert f"resume {cfg.name()}: 3 finished stages" in out and "stage 3 (3: tv_monitor) already done" in out
    assert "stage 4 (4: sofa) already done" not in out
    assert asked == [4] and "stage 2 (2) is finished and cnav continues from its checkpoint" in out
    resumed = json.loads((fresh / cfg.name() / "results.json").read_text())
    assert resumed["memory"] == json.loads((run_dir / "results.json").read_text())["memory"]
    assert resumed["stages"][:3] == [json.loads((half / f"stage_{k}" / "result.json").read_text()) for k in (1, 2, 3)]
    again = load_policy(fresh / cfg.name() / "stage_4" / "policy.pt").state_dict()
    assert all(torch.equal(again[n], uninterrupted[n]) for n in uninterrupted)
    commit_run(fresh / cfg.name(), benchmarks, command="python scripts/run_benchmark.py --committed ...")
    assert not saved.exists() and (benchmarks / "hm3d-tiny" / cfg.name() / "results.json").is_file()


def test_progress_commits_refuse_what_they_cannot_carry(finished_run, tmp_path, monkeypatch):
    """One line each: a run with no finished stage, a checkpoint too large for git, a progress commit over one
    with more finished stages, a restore over a run folder of another configuration, a restored folder whose
    stage 1 has no checkpoint as another run's stage-1 source, a finished stage without its checkpoint to resume
    from. A restore fills a local folder with fewer finished stages and leaves one with more alone."""
    from dataclasses import replace

    import continual.progress_commit as progress
    from continual.runner import check_first_stage_source, check_resumable

    cfg, _, _ = finished_run
    run_dir = tmp_run_dir(cfg)
    one, two = tmp_path / "one" / cfg.name(), tmp_path / "two" / cfg.name()
    for folder, drop in ((one, (2, 3, 4)), (two, (3, 4))):
        shutil.copytree(run_dir, folder)
        for k in drop:
            shutil.rmtree(folder / f"stage_{k}")
    root = tmp_path / "benchmarks"
    with monkeypatch.context() as m:
        m.setattr(progress, "MAX_PROGRESS_FILE_BYTES", 1024)
        with pytest.raises(progress.ProgressError, match="has to finish on one machine"):
            progress.commit_progress(two, root, command="x")
    script = _commit_run_script()  # the CLI: an unfinished run with --in-progress is committed as progress
    script.main(script.Args(runs=(two,), command="x", to=root, in_progress=True))
    saved = progress.progress_root(root, cfg.split, cfg.preset) / cfg.name()
    assert progress.finished_stages(saved) == 2
    assert "environment" in progress.read_stage_done(saved / "stage_2")
    assert progress.read_stage_done(saved / "stage_3") is None
    with pytest.raises(progress.ProgressError, match="holds 2 finished stages"):
        progress.commit_progress(one, root, command="x")
    local = tmp_path / "local" / cfg.name()
    shutil.copytree(one, local)
    assert progress.restore_progress(saved, local) == 2 and (local / "stage_2" / "policy.pt").is_file()
    assert progress.restore_progress(saved, run_dir) == 4  # a folder with more finished stages is left alone
    assert (run_dir / "stage_2" / "policy.pt").is_file() and (run_dir / "stage_4" / "done.json").is_file()
    shutil.rmtree(one / "stage_1")
    with pytest.raises(progress.ProgressError, match="no finished stage"):
        progress.commit_progress(one, root, command="x")
    other = tmp_path / "other" / cfg.name()
    other.mkdir(parents=True)
    config = json.loads((run_dir / "config.json").read_text())
    config["identity"]["seed"] = 7
    (other / "config.json").write_text(json.dumps(config))
    with pytest.raises(progress.ProgressError, match="another configuration"):
        progress.restore_progress(saved, other)
    (saved / "stage_1" / "policy.pt").unlink()
    with pytest.raises(RunError, match="no policy.pt and strategy/ to adopt"):
        check_first_stage_source(replace(cfg, method="finetune", ablations=()), saved, None)
    (saved / "stage_2" / "policy.pt").unlink()
    with pytest.raises(RunError, match="has no policy.pt to continue from"):
        check_resumable(saved)


def _commit_run_script():
    import importlib.util

    spec = importlib.util.spec_from_file_location("commit_run_script", Path(__file__).parents[1] / "scripts" /
                                                  "commit_run.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve string annotations through sys.modules
    spec.loader.exec_module(module)
    return module


def test_a_finished_stage_recorded_before_its_summary_loads_its_demonstrations_again(finished_run, tmp_path,
                                                                                     monkeypatch):
    """A `done.json` written before the demonstration summary was recorded (the committed grid's runs) cannot
    give the memory report its raw-replay reference, so such a finished stage's demonstrations are loaded again
    on a resume, as they were before; the stages that carry the summary are not."""
    import continual.runner as runner

    class Stop(Exception):
        pass

    cfg, _, _ = finished_run
    old = tmp_path / "runs" / cfg.name()
    shutil.copytree(tmp_run_dir(cfg), old)
    shutil.rmtree(old / "stage_4")
    (old / "results.json").unlink()
    done = json.loads((old / "stage_2" / "done.json").read_text())
    (summary,) = done["demonstrations"].values()  # stage 2 has one category
    assert summary["trajectories"] > 0 and summary["mean_length"] > 0
    del done["demonstrations"]
    (old / "stage_2" / "done.json").write_text(json.dumps(done))
    asked: list[int] = []
    real = runner.stage_features

    def until_stage_4(c, stage, backbones):
        asked.append(stage)
        if stage == 4:
            raise Stop
        return real(c, stage, backbones)

    monkeypatch.setattr(runner, "stage_features", until_stage_4)
    with pytest.raises(Stop):
        run_stages(_cfg(tmp_path), progress=False)
    assert asked == [2, 4]


def test_a_replay_run_carries_its_memory_as_references_across_machines(finished_run, tmp_path, monkeypatch):
    """Replay's checkpoint names its stored trajectories instead of holding them, so its progress commit is
    small; restored on a fresh folder, the run copies them again out of stage 1's data and trains stage 2 to
    the uninterrupted run's weights. (Both runs stop when stage 3 asks for its data, to keep the test short.)"""
    import continual.runner as runner
    from agents.bc import load_policy
    from continual.progress_commit import commit_progress, restore_progress

    class Stop(Exception):
        pass

    real = runner.stage_features

    def until_stage_3(cfg, stage, backbones):
        if stage == 3:
            raise Stop
        return real(cfg, stage, backbones)

    monkeypatch.setattr(runner, "stage_features", until_stage_3)  # finished_run left the demos and features
    replay = _cfg(tmp_path, method="replay", out=str(tmp_path / "runs"))
    with pytest.raises(Stop):
        run_stages(replay, progress=False)
    run_dir = tmp_run_dir(replay)
    state = run_dir / "stage_1" / "strategy" / "state.pt"
    kept = torch.load(state, weights_only=True)
    assert "memory" not in kept and len(kept["memory_refs"]) > 0 and state.stat().st_size < 64 * 1024
    uninterrupted = load_policy(run_dir / "stage_2" / "policy.pt").state_dict()
    memory = json.loads((run_dir / "stage_2" / "strategy" / "strategy.json").read_text())["memory"]
    shutil.rmtree(run_dir / "stage_2")
    saved = commit_progress(run_dir, tmp_path / "benchmarks", command="x")
    fresh = tmp_path / "fresh"
    assert restore_progress(saved, fresh / replay.name()) == 1
    with pytest.raises(Stop):
        run_stages(_cfg(tmp_path, method="replay", out=str(fresh)), progress=False)
    resumed = load_policy(fresh / replay.name() / "stage_2" / "policy.pt").state_dict()
    assert all(torch.equal(resumed[n], uninterrupted[n]) for n in uninterrupted)
    summary = fresh / replay.name() / "stage_2" / "strategy" / "strategy.json"
    assert json.loads(summary.read_text())["memory"] == memory

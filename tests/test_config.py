"""One configuration (`agents.config`): the stage runner, single-stage training and DAgger share the option
groups, their scripts parse the configurations directly (every field a flag, flags keep their names, core
options first, defaults printed once), and `run_benchmark.py` asks for --yes before a long grid."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import types
import typing
from dataclasses import fields
from pathlib import Path

import pytest
import tyro

from agents.config import (
    BcOptions,
    DataOptions,
    DecodingOptions,
    EvalOptions,
    PolicyOptions,
    TrainOptions,
    cli_config,
)
from agents.dagger import DaggerConfig
from agents.single_stage import SingleStageConfig
from continual.benchmark import GridError, estimate_minutes, run_benchmark
from continual.runner import RunConfig

SCRIPTS = Path(__file__).resolve().parent.parent / "scripts"
CONFIGS = {"run_stages": RunConfig, "train_policy": SingleStageConfig, "dagger": DaggerConfig}
FLAG_NAMES = {"ablations": "ablation"}  # fields whose flag has another name (the one users rely on)


def script_module(name: str):
    spec = importlib.util.spec_from_file_location(f"{name}_script", SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve string annotations through sys.modules
    spec.loader.exec_module(module)
    return module


def other_value(annotation, default) -> tuple[list[str], object]:
    """Command-line words that set a field of this type to a value other than `default`, and that value."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):  # X | None: an X
        annotation = args[0]
    if annotation is bool:  # the flag itself (--x or --no-x)
        return [], not default
    if annotation is int:
        return ["3"], 3
    if annotation is float:
        return ["0.25"], 0.25
    if annotation is str:
        return ["x"], "x"
    if typing.get_origin(annotation) is tuple:
        item = typing.get_args(annotation)[0]
        return (["4", "3", "2", "1"], (4, 3, 2, 1)) if item is int else (["no_kd"], ("no_kd",))
    raise AssertionError(f"no test value for {annotation}")


@pytest.mark.parametrize("script", sorted(CONFIGS))
def test_every_field_is_a_flag_of_its_script(script):
    config = CONFIGS[script]
    hints = typing.get_type_hints(config)
    words, expected = [], {}
    for f in fields(config):
        if f.name == "policy_overrides":
            continue
        default = f.default
        value_words, value = other_value(hints[f.name], default)
        flag = "--" + FLAG_NAMES.get(f.name, f.name).replace("_", "-")
        if isinstance(value, bool):
            flag = flag if value else "--no-" + flag[2:]
        words += [flag, *value_words]
        expected[f.name] = value
    parsed = cli_config(config, args=words)
    assert {k: getattr(parsed, k) for k in expected} == expected
    assert script_module(script).__dict__[config.__name__] is config  # the script parses this configuration


def test_the_three_configurations_share_the_groups():
    for config in CONFIGS.values():
        assert issubclass(config, DataOptions) and issubclass(config, TrainOptions)
        assert issubclass(config, EvalOptions) and issubclass(config, DecodingOptions)
    for config in (RunConfig, SingleStageConfig):
        assert issubclass(config, BcOptions)
    shared = {f.name for f in fields(DataOptions)} | {f.name for f in fields(TrainOptions)}
    for config in CONFIGS.values():  # declared once: no configuration re-declares a group's field ...
        own = set(config.__dict__.get("__annotations__", {}))
        assert own & shared <= {"epochs"}, config  # ... except DAgger's epochs, which has its own default (5)
    assert DaggerConfig().epochs == 5 and RunConfig().epochs is None


def test_policy_options_fill_the_overrides_and_defaults_leave_the_paper_policy():
    cfg = cli_config(RunConfig, args=["--goal-cues", "--progress-loss", "0.5", "--decoding", "sample"])
    assert cfg.policy_overrides == {"goal_cues": True, "progress_loss": 0.5} and cfg.decoding == "sample"
    assert cli_config(SingleStageConfig, args=[]).policy_overrides == {}
    assert PolicyOptions().policy_overrides() == {}
    assert cli_config(SingleStageConfig, args=["--attention-dropout", "0"]).policy_overrides == {
        "attention_dropout": 0.0}  # 0 is a choice, not the default (None)
    assert DecodingOptions().decoding_kwargs() == {"decoding": "greedy", "temperature": 1.0, "stop_threshold": 0.0,
                                                   "stop_gate": 0.0, "stop_distance": 0.0,
                                                   "stop_approach": 0.0, "stop_walk": 0.0}
    args = tyro.cli(script_module("evaluate_policy").Args, args=["--decoding", "sample"])
    assert args.decoding_kwargs()["decoding"] == "sample"


def test_decoding_options_travel_as_one_object_from_any_configuration():
    """A configuration that inherits the group hands the rollout a plain `DecodingOptions` with its values
    (what evaluation, DAgger and the workers take), and says whether a stop rule reads the goal detector."""
    cfg = cli_config(RunConfig, args=["--goal-cues", "--decoding", "sample", "--temperature", "0.5",
                                      "--stop-approach", "1.5"])
    options = cfg.decoding_options()
    assert type(options) is DecodingOptions
    assert options == DecodingOptions(decoding="sample", temperature=0.5, stop_approach=1.5)
    assert options.uses_detector and cfg.uses_detector
    assert not DecodingOptions(stop_threshold=0.5).uses_detector
    assert DecodingOptions(stop_walk=0.8).uses_detector
    assert all(DecodingOptions(**{name: 0.3}).uses_detector for name in ("stop_gate", "stop_distance"))


def help_text(config, capsys, *extras) -> str:
    with pytest.raises(SystemExit):
        cli_config(config, *extras, args=["--help"])
    return capsys.readouterr().out


@pytest.mark.parametrize("config,first", [(RunConfig, ["arch", "method", "ablation"]),
                                          (SingleStageConfig, ["arch", "stage"]),
                                          (DaggerConfig, ["checkpoint", "stage", "rounds"])])
def test_help_lists_core_options_first_and_each_default_once(config, first, capsys):
    text = help_text(config, capsys)
    lines = [line.strip("│ ") for line in text.splitlines()]  # boxed on a terminal, plain in a pipe
    flags = [line.split()[0] for line in lines if line.startswith("--") and not line.startswith("---")]
    assert flags[:len(first)] == ["--" + name for name in first]
    assert "--split" in flags[:8] and "--preset" in flags[:8]
    joined = " ".join(lines)
    assert "default: the" not in joined and "(default: all" not in joined  # the docstrings never repeat it
    options = [f for f in fields(config) if f.name != "policy_overrides"]
    if len(options) < len(fields(config)):
        options += fields(PolicyOptions)
    assert joined.count("(default:") == len(options)  # one per option


def test_run_benchmark_defaults_to_a_grid_of_minutes_and_asks_for_yes_before_a_long_one(tmp_path, capsys):
    module = script_module("run_benchmark")
    opts = cli_config(module.Options, args=[])
    assert opts.preset == "tiny" and not opts.yes
    grid = [RunConfig(arch=a, method=m, preset=opts.preset, out=str(tmp_path)) for a in opts.archs
            for m in opts.methods]
    assert estimate_minutes(grid) <= opts.max_minutes
    with pytest.raises(GridError, match="--yes"):
        run_benchmark(["transformer", "bev"], ["finetune", "cnav"], preset="small", out=str(tmp_path),
                      max_minutes=opts.max_minutes)
    assert "estimated about 8 h" in capsys.readouterr().out
    with pytest.raises(GridError, match="no estimate"):
        run_benchmark(["transformer"], ["finetune"], preset="paper", out=str(tmp_path), max_minutes=1e9)
    assert not any(tmp_path.iterdir())  # nothing ran


def test_teacher_forcing_script_refuses_a_missing_checkpoint_in_one_line(tmp_path):
    proc = subprocess.run([sys.executable, str(SCRIPTS / "teacher_forcing.py"), "--checkpoint",
                           str(tmp_path / "none.pt"), "--preset", "tiny"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "none.pt" in lines[0]


def test_run_benchmark_script_stops_before_a_long_grid_in_one_line(tmp_path):
    proc = subprocess.run([sys.executable, str(SCRIPTS / "run_benchmark.py"), "--archs", "bev", "--methods", "finetune",
                           "cnav", "--preset", "small", "--out", str(tmp_path)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and "estimated about 4 h" in proc.stdout
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "--yes" in lines[0]
    assert not any(tmp_path.iterdir())

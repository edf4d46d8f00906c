"""The option groups the scripts share (`continual.cli_options`): same flags, same run configuration."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
import tyro

from continual.cli_options import DecodingOptions, TrainingOptions

SCRIPTS = Path(__file__).resolve().parent.parent / "scripts"


def script_args(name: str):
    spec = importlib.util.spec_from_file_location(f"{name}_script", SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve string annotations through sys.modules
    spec.loader.exec_module(module)
    return module.Args


@pytest.mark.parametrize("name", ["train_policy", "run_stages", "run_benchmark"])
def test_training_scripts_share_the_policy_demo_and_decoding_flags(name):
    args = tyro.cli(script_args(name), args=["--goal-cues", "--progress-loss", "0.5", "--demo-expert", "search",
                                             "--length-buckets", "8", "--decoding", "sample", "--temperature",
                                             "0.7", "--stop-threshold", "0.3", "--stop-gate", "0.2",
                                             "--backbones", "elsewhere"])
    assert args.policy_overrides() == {"goal_cues": True, "progress_loss": 0.5}
    assert args.decoding_kwargs() == {"decoding": "sample", "temperature": 0.7, "stop_threshold": 0.3,
                                      "stop_gate": 0.2}
    assert (args.demo_expert, args.length_buckets, args.backbones) == ("search", 8, "elsewhere")


def test_defaults_leave_the_paper_policy_and_greedy_decoding():
    assert TrainingOptions().policy_overrides() == {}
    assert DecodingOptions().decoding_kwargs() == {"decoding": "greedy", "temperature": 1.0, "stop_threshold": 0.0,
                                                   "stop_gate": 0.0}
    args = tyro.cli(script_args("evaluate_policy"), args=["--decoding", "sample"])
    assert args.decoding_kwargs()["decoding"] == "sample"


def test_teacher_forcing_script_refuses_a_missing_checkpoint_in_one_line(tmp_path):
    import subprocess

    proc = subprocess.run([sys.executable, str(SCRIPTS / "teacher_forcing.py"), "--checkpoint",
                           str(tmp_path / "none.pt"), "--preset", "tiny"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "none.pt" in lines[0]

"""Weight averaging (`agents.weight_average`, `scripts/average_policies.py`): exact arithmetic, refusals."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from agents.bc import load_policy, read_checkpoint, save_policy
from agents.policy import PolicyConfig
from agents.registry import make_policy
from agents.weight_average import WeightAverageError, average_checkpoints, average_state_dicts
from continual.strategies import StrategyError, merge_state_dicts

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.usefixtures("one_thread")
TINY = PolicyConfig(rgb_dim=16, depth_dim=8, rnn_hidden=64, d_model=64, num_heads=4, ff_dim=128,
                    transformer_layers=2, bev_dim=16, bev_size=16, llm_hidden=64, llm_layers=2, llm_heads=4,
                    llm_kv_heads=2, llm_intermediate=128)


def _policy(seed: int):
    torch.manual_seed(seed)
    return make_policy("bev", TINY).eval()


def test_average_state_dicts_is_the_weighted_mean_and_keeps_integer_entries():
    a = {"w": torch.tensor([0.0, 4.0]), "h": torch.tensor([1.0], dtype=torch.float16), "n": torch.tensor(3)}
    b = {"w": torch.tensor([2.0, 0.0]), "h": torch.tensor([3.0], dtype=torch.float16), "n": torch.tensor(7)}
    out = average_state_dicts([a, b], [0.75, 0.25])
    assert torch.equal(out["w"], torch.tensor([0.5, 3.0]))
    assert out["h"].dtype == torch.float16 and float(out["h"]) == 1.5
    assert int(out["n"]) == 3, "integer entries keep the first state's value"


@pytest.mark.parametrize("weights, match", [([0.5, 0.6], "sum to 1"), ([1.5, -0.5], "non-negative"),
                                            ([1.0], "one weight per state")])
def test_average_state_dicts_refuses_bad_weights(weights, match):
    state = {"w": torch.zeros(1)}
    with pytest.raises(WeightAverageError, match=match):
        average_state_dicts([state, state], weights)


def test_average_state_dicts_refuses_other_keys_and_merge_says_so_as_a_strategy_error():
    with pytest.raises(WeightAverageError, match="different keys"):
        average_state_dicts([{"a": torch.zeros(1)}, {"b": torch.zeros(1)}], [0.5, 0.5])
    with pytest.raises(StrategyError, match="^merge: cannot average state dicts with different keys"):
        merge_state_dicts({"a": torch.zeros(1)}, {"b": torch.zeros(1)})


def test_average_checkpoints_averages_every_weight(tmp_path):
    paths = [save_policy(tmp_path / f"{s}.pt", _policy(s), backbones_id="bb-1") for s in (0, 1, 2)]
    soup, ingredients = average_checkpoints(paths)
    states = [read_checkpoint(p)["state_dict"] for p in paths]
    assert [(i["checkpoint"], i["sha256"]) for i in ingredients] == [(str(p), read_checkpoint(p)["sha256"])
                                                                      for p in paths]
    assert [i["weight"] for i in ingredients] == [1 / 3] * 3
    for key, value in soup.state_dict().items():
        if value.is_floating_point():
            expected = sum(s[key].double() for s in states) / 3
            torch.testing.assert_close(value.double(), expected, rtol=0, atol=1e-6)
    assert soup.backbones_id == "bb-1" and soup.arch == "bev"


def test_average_checkpoints_refuses_other_models(tmp_path):
    a = save_policy(tmp_path / "a.pt", _policy(0), backbones_id="bb-1")
    b = save_policy(tmp_path / "b.pt", _policy(1), backbones_id="bb-2")
    with pytest.raises(WeightAverageError, match="other backbones"):
        average_checkpoints([a, b])
    torch.manual_seed(0)
    c = save_policy(tmp_path / "c.pt", make_policy("rnn", TINY), backbones_id="bb-1")
    with pytest.raises(WeightAverageError, match="another arch"):
        average_checkpoints([a, c])
    with pytest.raises(WeightAverageError, match="at least two"):
        average_checkpoints([a])


def test_average_policies_script_writes_a_loadable_checkpoint_naming_its_ingredients(tmp_path):
    a = save_policy(tmp_path / "a.pt", _policy(0))
    b = save_policy(tmp_path / "b.pt", _policy(1))
    out = tmp_path / "soup" / "policy.pt"
    script = [sys.executable, str(ROOT / "scripts" / "average_policies.py")]
    done = subprocess.run([*script, "--checkpoints", str(a), str(b), "--weights", "0.25", "0.75", "--out", str(out)],
                          capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    ingredients = read_checkpoint(out)["extra"]["averaged_from"]
    assert [i["weight"] for i in ingredients] == [0.25, 0.75]
    assert [i["sha256"] for i in ingredients] == [read_checkpoint(a)["sha256"], read_checkpoint(b)["sha256"]]
    assert json.loads(done.stdout)["out"] == str(out)
    key = next(k for k, v in _policy(0).state_dict().items() if v.is_floating_point())
    expected = 0.25 * read_checkpoint(a)["state_dict"][key] + 0.75 * read_checkpoint(b)["state_dict"][key]
    torch.testing.assert_close(load_policy(out).state_dict()[key], expected)
    refused = subprocess.run([*script, "--checkpoints", str(a), str(b), "--out", str(a)],
                             capture_output=True, text=True, cwd=ROOT)
    assert refused.returncode == 2 and refused.stderr.startswith("error: --out")
    assert read_checkpoint(a)["sha256"] == ingredients[0]["sha256"], "a refused run leaves its inputs alone"

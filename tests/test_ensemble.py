"""Policy ensembles (`agents.ensemble`, `evaluate_policy.py --ensemble`): the mixture, the members' own states,
closed-loop rollouts in one process and in workers, and the refusals."""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from tiny_models import TINY_POLICY, random_heads, tiny_backbone_config

from agents.backbones import small_backbones
from agents.bc import save_policy
from agents.config import DecodingOptions
from agents.ensemble import EnsembleError, PolicyEnsemble, load_ensemble
from agents.evaluation import evaluate_policy
from agents.registry import make_policy
from cnav_sapien.constants import MOVE_FORWARD, NO_PREV_ACTION, NUM_ACTIONS

ROOT = Path(__file__).resolve().parent.parent
IMAGE = 32
pytestmark = pytest.mark.usefixtures("one_thread")


def _policy(arch: str = "rnn", seed: int = 0, config=TINY_POLICY):
    torch.manual_seed(seed)
    return make_policy(arch, config).eval()


def _steps(n: int, batch: int = 3) -> list[TensorDict]:
    g = torch.Generator().manual_seed(7)
    return [TensorDict({"rgb_feat": torch.randn(batch, TINY_POLICY.rgb_dim, generator=g),
                        "depth_feat": torch.randn(batch, TINY_POLICY.depth_dim, generator=g),
                        "gps": torch.randn(batch, 2, generator=g), "compass": torch.randn(batch, 1, generator=g),
                        "prev_action": torch.full((batch,), NO_PREV_ACTION) if t == 0
                        else torch.randint(0, NUM_ACTIONS, (batch,), generator=g),
                        "objectgoal": torch.tensor([0, 1, 2][:batch])}, batch_size=[batch]) for t in range(n)]


def test_act_is_the_mixture_of_the_members_each_with_its_own_state():
    """Step by step, softmax of the ensemble's logits equals the mean of the members' softmax, where each
    member is run alone on the same steps (so each keeps its own recurrent state)."""
    a, b = _policy(seed=0), _policy(seed=1)
    ensemble = PolicyEnsemble([a, b])
    state, state_a, state_b = ensemble.initial_state(3), a.initial_state(3), b.initial_state(3)
    with torch.no_grad():
        for step in _steps(4):
            logits, state = ensemble.act(step, state)
            logits_a, state_a = a.act(step, state_a)
            logits_b, state_b = b.act(step, state_b)
            mixture = (logits_a.softmax(-1) + logits_b.softmax(-1)) / 2
            assert torch.allclose(logits.softmax(-1), mixture, atol=1e-6)
            assert not torch.allclose(logits_a.softmax(-1), logits_b.softmax(-1))  # the members differ
    assert ensemble.label == "ensemble of 2 rnn" and ensemble.arch == "rnn"


def test_the_product_is_the_renormalised_mean_of_log_probabilities():
    """combine="product": softmax(logits) is proportional to the geometric mean of the members'
    probabilities, so an action one member gives no weight gets none; an unknown combine is one line."""
    a, b = _policy(seed=0), _policy(seed=1)
    product = PolicyEnsemble([a, b], combine="product")
    step = _steps(1)[0]
    with torch.no_grad():
        logits, _ = product.act(step, product.initial_state(3))
        la, _ = a.act(step, a.initial_state(3))
        lb, _ = b.act(step, b.initial_state(3))
    geometric = (la.softmax(-1) * lb.softmax(-1)).sqrt()
    assert torch.allclose(logits.softmax(-1), geometric / geometric.sum(-1, keepdim=True), atol=1e-6)
    assert product.label == "ensemble of 2 rnn (product)"
    with pytest.raises(EnsembleError, match="combine must be one of mixture, product"):
        PolicyEnsemble([a, b], combine="vote")


def test_an_ensemble_of_one_policy_twice_plays_as_that_policy():
    """Closed loop in the simulator (sampled actions, seeded per episode, so the agent moves): the same
    episodes as the policy alone; and with two workers (the members travel as specs) the same again."""
    torch.manual_seed(0)
    backbones = small_backbones(tiny_backbone_config(IMAGE)).eval().requires_grad_(False)
    def walker():  # a random bev policy that prefers to walk, so that its choices move the agent
        policy = _policy("bev", seed=3)
        with torch.no_grad():
            policy.decoder.head.bias[MOVE_FORWARD] = 3.0
        return policy

    policy = walker()
    kwargs = dict(split="hm3d", preset="tiny", categories=["bed"], max_steps=12, episodes_limit=2, image_size=IMAGE,
                  progress=False, batch_envs=2, decoding_options=DecodingOptions(decoding="sample"))
    alone = evaluate_policy(policy, backbones, **kwargs)
    twice = PolicyEnsemble([policy, walker()])
    together = evaluate_policy(twice, backbones, **kwargs)
    in_workers = evaluate_policy(PolicyEnsemble([policy, walker()], combine="product"), backbones, workers=2,
                                 **kwargs)  # a product of one policy with itself is that policy too
    def outcome(result):  # p(stop) through log-mean-exp differs from the policy's own in the last float bits
        return [{k: v for k, v in e.to_json().items() if k != "stop_prob"} for e in result.episodes]

    assert outcome(together) == outcome(alone) and outcome(in_workers) == outcome(alone)
    assert all(math.isclose(e.stop_prob, a.stop_prob, rel_tol=1e-5) for e, a in zip(together.episodes,
                                                                                 alone.episodes, strict=True))
    assert any(e.path_length > 0 for e in alone.episodes)  # the policy's choices moved the agent
    assert together.policy == "ensemble of 2 bev"


def test_members_must_read_the_same_inputs():
    with pytest.raises(EnsembleError, match="at least two policies"):
        PolicyEnsemble([_policy()])
    with pytest.raises(EnsembleError, match="member 1 is arch 'transformer'"):
        PolicyEnsemble([_policy("rnn"), _policy("transformer")])
    with pytest.raises(EnsembleError, match=r"another policy config than member 0 \(rnn_hidden\)"):
        PolicyEnsemble([_policy(), _policy(config=replace(TINY_POLICY, rnn_hidden=16))])
    other = _policy()
    other.backbones_id = "bb-2"
    with pytest.raises(EnsembleError, match="trained on backbones bb-2"):
        PolicyEnsemble([_policy(), other])
    cues = replace(TINY_POLICY, goal_cues=True)
    first, second = _policy(config=cues), _policy(config=cues)
    first.encoder.goal_detector.load_heads(random_heads(TINY_POLICY.rgb_dim, TINY_POLICY.depth_dim, seed=0))
    second.encoder.goal_detector.load_heads(random_heads(TINY_POLICY.rgb_dim, TINY_POLICY.depth_dim, seed=1))
    with pytest.raises(EnsembleError, match="another goal detector"):
        PolicyEnsemble([first, second])
    second.encoder.goal_detector.load_heads(random_heads(TINY_POLICY.rgb_dim, TINY_POLICY.depth_dim, seed=0))
    assert PolicyEnsemble([first, second]).encoder.goal_detector is first.encoder.goal_detector


def test_load_ensemble_reads_checkpoints_and_checks_the_arch(tmp_path):
    paths = [save_policy(tmp_path / f"{s}.pt", _policy(seed=s)) for s in (0, 1)]
    ensemble = load_ensemble(paths, "rnn")
    assert ensemble.member_labels == [str(p) for p in paths]
    with torch.no_grad():
        logits, _ = ensemble.act(_steps(1)[0], ensemble.initial_state(3))
    assert logits.shape == (3, NUM_ACTIONS) and math.isclose(float(logits.exp().sum(-1)[0]), 1.0, rel_tol=1e-5)
    with pytest.raises(EnsembleError, match="at least two checkpoints"):
        load_ensemble(paths[:1])
    with pytest.raises(ValueError, match="holds arch 'rnn', not 'bev'"):
        load_ensemble(paths, "bev")


@pytest.mark.parametrize("extra, message", [
    (["--ensemble", "A.pt"], "error: an ensemble needs at least two checkpoints, got 1"),
    (["--ensemble", "A.pt", "B.pt", "--checkpoint", "A.pt"], "error: give exactly one of --checkpoint PATH"),
])
def test_cli_refuses_a_bad_ensemble_in_one_line(extra, message):
    out = subprocess.run([sys.executable, "scripts/evaluate_policy.py", "--preset", "tiny", *extra], cwd=ROOT,
                         capture_output=True, text=True)
    assert out.returncode == 2 and out.stderr.strip().startswith(message), out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_module_examples_run():
    import doctest

    import agents.ensemble as module

    result = doctest.testmod(module)
    assert result.attempted > 0 and result.failed == 0

"""Behaviour cloning: the inflection-weighted loss, the schedule, learning a toy task, checkpoints."""

from __future__ import annotations

import math

import pytest
import torch

from agents.bc import (
    PolicyCheckpointError,
    bc_loss,
    inflection_weights,
    load_policy,
    make_optimizer,
    progress_loss,
    progress_targets,
    save_policy,
    train_bc,
    warmup_linear_decay,
)
from agents.hyperparams import PAPER
from agents.policy import PolicyConfig
from agents.registry import ARCHS, make_policy
from agents.synthetic import random_batch, toy_batch
from cnav_sapien.constants import NUM_ACTIONS

pytestmark = pytest.mark.usefixtures("one_thread")


TINY = PolicyConfig(rgb_dim=16, depth_dim=8, rnn_hidden=64, d_model=64, num_heads=4, ff_dim=128,
                    transformer_layers=2, bev_dim=16, bev_size=16, llm_hidden=64, llm_layers=2, llm_heads=4,
                    llm_kv_heads=2, llm_intermediate=128)


def test_inflection_weights_by_hand():
    actions = torch.tensor([[1, 1, 2, 2, 1, 0]])
    mask = torch.tensor([[True, True, True, True, True, False]])
    g = PAPER.inflection_gamma
    expected = torch.tensor([[1.0, 1.0, 1 + g, 1.0, 1 + g, 0.0]])
    torch.testing.assert_close(inflection_weights(actions, mask), expected)


def test_bc_loss_by_hand():
    """Row 0: 3 valid steps, inflection at t=1; row 1: 1 valid step; row 2: empty (ignored)."""
    g = PAPER.inflection_gamma
    logits = torch.zeros(3, 3, 6)
    logits[0, 0, 1] = 2.0  # p(a=1) = e^2 / (e^2 + 5)
    actions = torch.tensor([[1, 3, 3], [0, 5, 5], [2, 2, 2]])
    mask = torch.tensor([[True, True, True], [True, False, False], [False, False, False]])
    nll_peaked = -math.log(math.exp(2) / (math.exp(2) + 5))
    nll_uniform = math.log(6)
    row0 = (nll_peaked + (1 + g) * nll_uniform + nll_uniform) / 3
    row1 = nll_uniform / 1
    assert bc_loss(logits, actions, mask).item() == pytest.approx((row0 + row1) / 2, rel=1e-6)


def test_warmup_then_linear_decay():
    param = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.AdamW([param], lr=1.0)
    sched = warmup_linear_decay(opt, total_steps=3000, warmup_steps=PAPER.warmup_steps)
    lrs = []
    for _ in range(3000):
        lrs.append(sched.get_last_lr()[0])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx(1 / 1000)
    assert lrs[999] == pytest.approx(1.0)
    assert lrs[2000] == pytest.approx(0.5)
    assert lrs[-1] == pytest.approx(1 / 2000)
    short = warmup_linear_decay(torch.optim.AdamW([param], lr=1.0), total_steps=300)
    assert short.lr_lambdas[0](29) == pytest.approx(1.0)  # 10 % warm-up for short runs


def test_llm_optimizer_uses_the_paper_lr_and_weight_decay():
    opt = make_optimizer(make_policy("llm", TINY))
    assert opt.param_groups[0]["lr"] == PAPER.lr_llm
    assert opt.param_groups[0]["weight_decay"] == PAPER.weight_decay_llm
    assert make_optimizer(make_policy("rnn", TINY)).param_groups[0]["lr"] == PAPER.lr


@pytest.mark.parametrize("arch", ARCHS)
def test_each_arch_learns_a_toy_task(arch):
    torch.manual_seed(0)
    policy = make_policy(arch, TINY)
    steps = 200
    data = [toy_batch(arch, TINY, batch_size=16, steps=10, seed=s) for s in range(8)]
    result = train_bc(policy, lambda: data, steps=steps, lr=3e-3, progress=False)
    assert result["steps"] == steps
    test = toy_batch(arch, TINY, batch_size=32, steps=10, seed=100)
    policy.eval()
    with torch.no_grad():
        accuracy = (policy(test)["logits"].argmax(-1) == test["action"]).float().mean().item()
    assert accuracy > 0.9, f"{arch}: accuracy {accuracy:.2f} after {steps} steps"


def test_extra_loss_hook_and_logs():
    policy = make_policy("transformer", TINY)
    data = [random_batch("transformer", TINY, batch_size=4, steps=6)]
    seen = []

    def extra(pol, batch, out):
        assert set(out) == {"features", "logits"}
        penalty = out["features"].pow(2).mean()
        return 0.1 * penalty, {"penalty": penalty.item()}

    result = train_bc(policy, lambda: data, epochs=5, extra_loss=extra, progress=False, log_every=1,
                      on_log=seen.append)
    assert result["steps"] == 5 and len(seen) == 5
    assert {"bc_loss", "penalty", "loss", "lr"} <= set(result["final"])
    assert result["final"]["loss"] == pytest.approx(result["final"]["bc_loss"] + 0.1 * result["final"]["penalty"])
    # the mean over the last 5 % of the steps (here one step: the last one), less noisy than one batch
    assert result["final_mean"] == {"bc_loss": pytest.approx(result["final"]["bc_loss"]),
                                    "loss": pytest.approx(result["final"]["loss"]), "steps": 1}
    longer = train_bc(policy, lambda: data, epochs=40, progress=False, log_every=1, on_log=(logged := []).append)
    assert longer["final_mean"]["steps"] == 2
    assert longer["final_mean"]["bc_loss"] == pytest.approx(sum(r["bc_loss"] for r in logged[-2:]) / 2)


def test_progress_targets_by_hand():
    """exp(-steps left until the last valid step / horizon), 0 on padding."""
    mask = torch.tensor([[True, True, True, False], [True, True, True, True]])
    got = progress_targets(mask, horizon=2.0)
    want = torch.tensor([[math.exp(-1.0), math.exp(-0.5), 1.0, 0.0],
                         [math.exp(-1.5), math.exp(-1.0), math.exp(-0.5), 1.0]])
    torch.testing.assert_close(got, want)
    logit = torch.zeros(2, 4)
    bce = -(want * math.log(0.5) + (1 - want) * math.log(0.5))  # BCE at p = 0.5 is log 2 whatever the target
    assert progress_loss(logit, mask, 2.0).item() == pytest.approx(bce[mask].mean().item())
    assert progress_loss(logit, torch.zeros_like(mask), 2.0).item() == 0.0


def test_progress_head_trains_and_round_trips(tmp_path):
    """With progress_loss > 0 the policy gets a proximity head, its loss is added to BC and logged, it falls
    while training, and a checkpoint restores it; a negative weight is one clear error."""
    cfg = PolicyConfig(**{**TINY.to_dict(), "progress_loss": 0.5})
    torch.manual_seed(0)
    policy = make_policy("rnn", cfg)
    data = [random_batch("rnn", cfg, batch_size=8, steps=12, seed=s, lengths=torch.randint(4, 13, (8,)))
            for s in range(4)]
    seen = []
    result = train_bc(policy, lambda: data, steps=60, lr=3e-3, progress=False, log_every=1, on_log=seen.append)
    final = result["final"]
    assert final["loss"] == pytest.approx(final["bc_loss"] + 0.5 * final["progress_loss"])
    assert seen[-1]["progress_loss"] < seen[0]["progress_loss"]
    assert "progress_logit" not in make_policy("rnn", TINY)(data[0])
    loaded = load_policy(save_policy(tmp_path / "p.pt", policy.eval(), cfg), "rnn").eval()
    with torch.no_grad():
        torch.testing.assert_close(loaded(data[0])["progress_logit"], policy(data[0])["progress_logit"])
    with pytest.raises(ValueError, match="progress_loss must be >= 0"):
        PolicyConfig(**{**TINY.to_dict(), "progress_loss": -1.0})


@pytest.mark.parametrize("arch", ARCHS)
def test_checkpoint_round_trip(tmp_path, arch):
    policy = make_policy(arch, TINY).eval()
    path = save_policy(tmp_path / f"{arch}.pt", policy, TINY, extra={"stage": 1})
    loaded = load_policy(path, arch).eval()
    assert loaded.arch == arch and loaded.config == TINY
    batch = random_batch(arch, TINY, batch_size=2, steps=5)
    with torch.no_grad():
        torch.testing.assert_close(loaded(batch)["logits"], policy(batch)["logits"], rtol=0, atol=0)


def test_checkpoint_refuses_another_arch(tmp_path):
    path = save_policy(tmp_path / "rnn.pt", make_policy("rnn", TINY))
    with pytest.raises(PolicyCheckpointError) as e:
        load_policy(path, "transformer")
    assert str(e.value) == f"policy checkpoint {path} holds arch 'rnn', not 'transformer'"


def test_checkpoint_refuses_corrupt_files(tmp_path):
    path = save_policy(tmp_path / "p.pt", make_policy("rnn", TINY))
    data = bytearray(path.read_bytes())
    flipped = tmp_path / "flipped.pt"
    data[int(len(data) * 0.6)] ^= 0xFF  # inside the weights: torch.load alone would not notice
    flipped.write_bytes(bytes(data))
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[:1000])
    for bad, message in ((flipped, "is corrupt"), (truncated, "is unreadable"), (tmp_path / "no.pt", "not found")):
        with pytest.raises(PolicyCheckpointError, match=message) as e:
            load_policy(bad)
        assert "\n" not in str(e.value)


def test_save_refuses_a_foreign_config(tmp_path):
    with pytest.raises(PolicyCheckpointError, match="is not the policy's own config"):
        save_policy(tmp_path / "p.pt", make_policy("rnn", TINY), PolicyConfig())


class FixedLogits(torch.nn.Module):
    """A stand-in policy whose logits pick the given actions."""

    def __init__(self, picks: torch.Tensor):
        super().__init__()
        self.picks = picks

    def forward(self, batch):
        return {"logits": torch.nn.functional.one_hot(self.picks, NUM_ACTIONS).float() * 10.0}


def test_teacher_forced_metrics_count_steps_inflections_and_stops():
    from agents.bc import teacher_forced_metrics

    # row 0 (4 steps): one wrong step, a premature stop at t=1, its final stop; row 1 (2 steps, then padding
    # the policy would stop on): final stop missed, padding never counts
    actions = torch.tensor([[1, 1, 2, 0], [3, 0, 0, 0]])
    picks = torch.tensor([[1, 0, 2, 0], [3, 1, 0, 0]])
    mask = torch.tensor([[True, True, True, True], [True, True, False, False]])
    metrics = teacher_forced_metrics(FixedLogits(picks), [{"action": actions, "mask": mask}])
    assert (metrics["trajectories"], metrics["steps"]) == (2, 6)
    assert metrics["accuracy"] == pytest.approx(4 / 6)
    assert metrics["inflection_accuracy"] == pytest.approx(2 / 3)  # 1->2, 2->0 right; 3->0 wrong
    assert metrics["final_stop_predicted"] == 0.5 and metrics["premature_stop"] == 0.5
    assert metrics["bc_loss"] > 0


def test_validation_keeps_the_weights_with_the_lowest_held_out_loss():
    from agents.files import state_dict_digest

    torch.manual_seed(0)
    policy = make_policy("rnn", TINY)
    data = [random_batch("rnn", TINY, batch_size=4, steps=6)]
    scores = iter([3.0, 1.0, 2.0, 4.0])  # the second check (step 4) is the best
    digests = []

    def validate(p):
        p.eval()  # as teacher_forced_metrics leaves it: train_bc must switch back to training
        digests.append(state_dict_digest(p.state_dict()))
        return next(scores)

    modes = []
    result = train_bc(policy, lambda: data, steps=8, validate=validate, validate_every=2, progress=False,
                      log_every=1, on_log=lambda logs: modes.append(policy.training))
    assert [v["step"] for v in result["validation"]] == [2, 4, 6, 8]
    assert result["best_step"] == 4 and result["best_val_loss"] == 1.0
    assert state_dict_digest(policy.state_dict()) == digests[1]
    assert modes[2:7] and all(modes[2:7])  # steps after a check trained in train mode

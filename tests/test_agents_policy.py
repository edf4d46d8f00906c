"""NavPolicy for every arch: shapes, causality, step-by-step act == sequence forward, feature replay, errors."""

from __future__ import annotations

import copy

import pytest
import torch

from agents.hyperparams import PAPER
from agents.policy import NavPolicy, PolicyConfig, PolicyError
from agents.registry import ARCHS, make_policy
from agents.synthetic import random_batch
from cnav_sapien.constants import NUM_ACTIONS

B, T = 3, 9


@pytest.fixture(scope="module")
def policies() -> dict[str, NavPolicy]:
    torch.manual_seed(0)
    return {arch: make_policy(arch).eval() for arch in ARCHS}


@pytest.mark.parametrize("arch", ARCHS)
def test_shapes(policies, arch):
    policy = policies[arch]
    batch = random_batch(arch, policy.config, batch_size=B, steps=T)
    out = policy(batch)
    expected_d = {"rnn": 512, "transformer": 512, "bev": 512 + policy.config.bev_dim, "llm": 896}[arch]
    assert out["features"].shape == (B, T, expected_d) == (B, T, policy.feature_dim)
    assert out["logits"].shape == (B, T, NUM_ACTIONS)
    assert torch.isfinite(out["logits"]).all()


def test_encoder_dims_follow_the_paper(policies):
    assert tuple(policies["rnn"].encoder.parts.values()) == PAPER.proj_dims
    assert tuple(policies["llm"].encoder.parts.values()) == PAPER.proj_dims_llm
    assert policies["bev"].encoder.parts["bev"] == policies["bev"].config.bev_dim


@pytest.mark.parametrize("arch", ARCHS)
def test_causal(policies, arch):
    policy = policies[arch]
    batch = random_batch(arch, policy.config, batch_size=B, steps=T, seed=1)
    cut = 4
    later = batch.clone()
    noise = random_batch(arch, policy.config, batch_size=B, steps=T, seed=2)
    for key in ("rgb_feat", "depth_feat", "gps", "compass", "prev_action", *(("bev_map",) if arch == "bev" else ())):
        later[key][:, cut + 1:] = noise[key][:, cut + 1:]
    with torch.no_grad():
        a, b = policy(batch)["logits"], policy(later)["logits"]
    torch.testing.assert_close(a[:, : cut + 1], b[:, : cut + 1], rtol=0, atol=1e-5)
    assert (a[:, cut + 1:] - b[:, cut + 1:]).abs().max() > 1e-3


@pytest.mark.parametrize("arch", ARCHS)
def test_act_equals_forward(policies, arch):
    policy = policies[arch]
    batch = random_batch(arch, policy.config, batch_size=B, steps=T, seed=3)
    with torch.no_grad():
        seq = policy(batch)["logits"]
        state = policy.initial_state(B)
        steps = []
        for t in range(T):
            logits, state = policy.act(batch[:, t], state)
            steps.append(logits)
    torch.testing.assert_close(torch.stack(steps, dim=1), seq, rtol=0, atol=2e-5)


@pytest.mark.parametrize("arch", ARCHS)
def test_decode_stored_features_with_a_minimal_batch(policies, arch):
    """Feature replay: stored h_t plus mask, objectgoal, action is all decode needs."""
    policy = policies[arch]
    batch = random_batch(arch, policy.config, batch_size=B, steps=T, seed=4,
                         lengths=torch.tensor([T, 5, 2]))
    with torch.no_grad():
        features = policy.encode(batch)
        replay = batch.select("mask", "objectgoal", "action")
        logits = policy.decode(features, replay)
        torch.testing.assert_close(logits, policy(batch)["logits"])


def test_llm_result_does_not_depend_on_batch_mates(policies):
    """Prompts are left-padded per batch; a row's logits equal those of the row decoded alone."""
    policy = policies["llm"]
    batch = random_batch("llm", policy.config, batch_size=B, steps=T, seed=5)
    batch["objectgoal"][0] = 3  # "chest of drawers": a longer prompt than most
    with torch.no_grad():
        together = policy(batch)["logits"]
        alone = torch.cat([policy(batch[i:i + 1])["logits"] for i in range(B)])
    torch.testing.assert_close(together, alone, rtol=0, atol=2e-5)


def test_transformer_sinusoidal_positions_and_max_len():
    config = PolicyConfig(positions="sinusoidal", max_len=6, d_model=32, num_heads=4, ff_dim=64)
    policy = make_policy("transformer", config).eval()
    assert policy(random_batch("transformer", config, batch_size=2, steps=6))["logits"].shape == (2, 6, NUM_ACTIONS)
    with pytest.raises(ValueError, match="exceeds the decoder's max_len 6"):
        policy(random_batch("transformer", config, batch_size=2, steps=7))


def test_learned_goal_table_and_text_table_differ_only_in_the_goal_part():
    text = make_policy("rnn", PolicyConfig(goal_embedding="text"))
    learned = make_policy("rnn", PolicyConfig(goal_embedding="learned"))
    assert text.encoder.goal_table.shape == (21, 384)
    assert text.feature_dim == learned.feature_dim == 512


def test_unknown_arch_message():
    with pytest.raises(PolicyError) as e:
        make_policy("rnnn")
    assert str(e.value) == "unknown arch 'rnnn' (expected one of: rnn, transformer, bev, llm)"


def test_bad_config_values_are_named():
    with pytest.raises(PolicyError, match="unknown goal embedding 'word2vec'"):
        make_policy("rnn", PolicyConfig(goal_embedding="word2vec"))
    with pytest.raises(PolicyError, match="unknown positions 'rope'"):
        make_policy("transformer", PolicyConfig(positions="rope"))
    with pytest.raises(PolicyError, match="unknown policy config keys \\['hiden'\\]"):
        PolicyConfig.from_dict({"hiden": 3})


@pytest.mark.parametrize("arch", ["transformer", "llm"])
def test_deepcopy_and_lora_injection(policies, arch):
    """Continual strategies copy the previous model and put LoRA on the decoder's linear layers."""
    from peft import LoraConfig, inject_adapter_in_model

    policy = copy.deepcopy(policies[arch])
    targets = ["qkv", "out", "fc1", "fc2"] if arch == "transformer" else ["q_proj", "k_proj", "v_proj", "o_proj"]
    lora = LoraConfig(r=PAPER.lora_rank, lora_alpha=PAPER.lora_alpha, lora_dropout=PAPER.lora_dropout,
                      target_modules=targets)
    inject_adapter_in_model(lora, policy.decoder)
    assert any("lora_A" in name for name, _ in policy.decoder.named_parameters())
    batch = random_batch(arch, policy.config, batch_size=2, steps=4)
    with torch.no_grad():
        torch.testing.assert_close(policy(batch)["logits"], policies[arch](batch)["logits"])  # B starts at 0


def test_bev_map_encoder_in_channels_last_equals_the_plain_layout():
    """The map encoder runs its convolutions in channels_last (for speed); output and gradients stay those
    of the same convolutions in the plain layout, to float rounding."""
    from agents.encoder import BevMapEncoder

    torch.manual_seed(0)
    enc = BevMapEncoder(channels=2, size=32, out_dim=16)
    maps = (torch.rand(6, 2, 32, 32) > 0.7).float()
    fast = enc(maps)
    fast.square().sum().backward()
    fast_grads = [p.grad.clone() for p in enc.parameters()]
    enc.zero_grad()
    plain = enc.fc(enc.convs(maps.contiguous()))
    plain.square().sum().backward()
    assert torch.allclose(fast, plain, atol=1e-5)
    for got, want in zip(fast_grads, (p.grad for p in enc.parameters()), strict=True):
        assert torch.allclose(got, want, rtol=1e-4, atol=1e-5)


def test_attention_dropout_apart_from_the_residual_dropout():
    """`attention_dropout` sets the attention probabilities' dropout alone (None: the decoder's `dropout`, as the
    checkpoints written before it); 0 leaves the residual dropout on, and a config without the key loads."""
    from agents.decoders.transformer import Block, CausalSelfAttention

    def rates(policy):
        return ({m.dropout for m in policy.modules() if isinstance(m, CausalSelfAttention)},
                {m.drop.p for m in policy.modules() if isinstance(m, Block)})

    small = dict(rgb_dim=8, depth_dim=4, d_model=16, num_heads=2, ff_dim=32)
    default = PAPER.transformer_dropout
    assert rates(make_policy("bev", PolicyConfig(**small))) == ({default}, {default})
    fused = make_policy("transformer", PolicyConfig(**small, attention_dropout=0.0))
    assert rates(fused) == ({0.0}, {default})
    assert PolicyConfig.from_dict({k: v for k, v in PolicyConfig().to_dict().items()
                                   if k != "attention_dropout"}).attention_dropout is None
    with pytest.raises(PolicyError, match="attention_dropout must be in"):
        PolicyConfig(attention_dropout=1.0)
    # with no dropout at all the training forward is deterministic and equals the eval forward
    plain = make_policy("transformer", PolicyConfig(**small, dropout=0.0, attention_dropout=0.0))
    batch = random_batch("transformer", plain.config, batch_size=2, steps=6, seed=0)
    train_logits = plain.train()(batch)["logits"]
    assert torch.allclose(train_logits, plain.eval()(batch)["logits"], atol=1e-6)


@pytest.mark.parametrize("arch", ["transformer", "bev", "rnn"])
def test_padded_steps_are_skipped_without_changing_the_valid_ones(policies, arch):
    """With a padded prefix mask the per-step layers run on the valid steps only (`agents.padding`): logits
    and gradients on the valid steps equal those of the full [B, T] layout (the same batch with every step
    marked valid), the padded steps' logits are zeros; a mask with holes runs on the full layout."""
    from agents.bc import bc_loss

    policy = copy.deepcopy(policies[arch])
    batch = random_batch(arch, policy.config, batch_size=B, steps=T, seed=6, lengths=torch.tensor([T, 5, 2]))
    full = batch.clone()
    full["mask"] = torch.ones_like(batch["mask"])
    valid = batch["mask"]

    def logits_and_grads(b):
        policy.zero_grad()
        logits = policy(b)["logits"]
        bc_loss(logits, batch["action"], valid).backward()  # the loss reads the valid steps only
        return logits, [p.grad.clone() for p in policy.parameters() if p.grad is not None]

    packed, packed_grads = logits_and_grads(batch)
    unpacked, unpacked_grads = logits_and_grads(full)
    torch.testing.assert_close(packed[valid], unpacked[valid], rtol=0, atol=2e-5)
    assert (unpacked[~valid] != 0).any()
    if arch != "rnn":  # the rnn decoder keeps the full layout; only its encoder skips the padding
        assert (packed[~valid] == 0).all()
    with torch.no_grad():
        assert (policy.encode(batch)[~valid] == 0).all() and (policy.encode(full)[~valid] != 0).any()
    for got, want in zip(packed_grads, unpacked_grads, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5)
    holes = batch.clone()
    holes["mask"] = valid.clone()
    holes["mask"][0, 1] = False  # valid steps after an invalid one: no longer a prefix
    with torch.no_grad():
        torch.testing.assert_close(policy(holes)["logits"], policy(full)["logits"])

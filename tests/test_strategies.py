"""Continual strategies on tiny policies and synthetic stages: each method's defining property, the hooks with
train_bc, state round trips, and the registry's errors."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from agents.batches import collate_trajectories
from agents.bc import bc_loss, load_policy, save_policy, train_bc
from agents.hyperparams import PAPER
from agents.policy import PolicyConfig
from agents.registry import make_policy
from agents.synthetic import toy_batch
from continual.strategies import (
    ABLATIONS,
    CNavStrategy,
    InMemoryStageData,
    StrategyError,
    available_methods,
    feature_distillation_loss,
    feature_replay_loss,
    kd_distance_for_split,
    load_strategy,
    lwf_kl,
    make_strategy,
)

CFG = PolicyConfig(rgb_dim=16, depth_dim=4, goal_embedding="learned", rnn_hidden=16, rnn_layers=1, d_model=16,
                   num_heads=2, ff_dim=32, transformer_layers=1, dropout=0.0, max_len=64, bev_size=8, bev_dim=8,
                   llm_hidden=32, llm_layers=1, llm_heads=2, llm_kv_heads=1, llm_intermediate=64)
STAGE_GOALS = ((0, 1), (2, 3))


@pytest.fixture(autouse=True)
def _few_threads():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def make_trajectories(arch: str, goals: tuple[int, ...], *, n: int = 8, steps: int = 24, seed: int = 0,
                      first_id: int = 0) -> list[TensorDict]:
    """`n` trajectories of 12..steps frames whose goal is drawn from `goals`, with category and traj_id."""
    batch = toy_batch(arch, CFG, batch_size=n, steps=steps, seed=seed, goals=goals)
    lengths = torch.randint(12, steps + 1, (n,), generator=torch.Generator().manual_seed(seed))
    trajectories = []
    for i in range(n):
        traj = batch[i, : int(lengths[i])].exclude("mask").clone()
        traj["category"] = traj["objectgoal"].clone()
        traj["traj_id"] = torch.full((int(lengths[i]),), first_id + i)
        trajectories.append(traj)
    return trajectories


def make_stages(arch: str, *, n: int = 8) -> list[InMemoryStageData]:
    stages: list[InMemoryStageData] = []
    for k, goals in enumerate(STAGE_GOALS):
        trajs = make_trajectories(arch, goals, n=n, seed=10 * k, first_id=100 * k)
        stages.append(InMemoryStageData(trajs, previous=list(stages), seed=k))
    return stages


def first_batch(stage: InMemoryStageData, batch_size: int = 4) -> TensorDict:
    return collate_trajectories(stage.trajectories[:batch_size])


def run_stage(strategy, k: int, policy, stage, *, steps: int = 0) -> dict:
    strategy.before_stage(k, policy, stage)
    result = {}
    if steps:
        result = train_bc(policy, lambda: strategy.training_batches(stage, 4), steps=steps,
                          extra_loss=strategy.extra_loss, progress=False, log_every=1)
    strategy.after_stage(k, policy, stage)
    return result


def perturb(policy, seed: int = 0) -> None:
    """Stand-in for a stage of training: move every parameter."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.05)


# ---- LwF -------------------------------------------------------------------------------------------------
def test_lwf_kl_is_zero_for_identical_models_and_positive_after_change():
    policy = make_policy("transformer", CFG).eval()
    stages = make_stages("transformer")
    strategy = make_strategy("lwf")
    assert strategy.coef == PAPER.lwf_coef
    run_stage(strategy, 0, policy, stages[0])
    strategy.before_stage(1, policy, stages[1])
    batch = first_batch(stages[1])
    loss, logs = strategy.extra_loss(policy, batch, policy(batch))
    assert abs(loss.item()) < 1e-7 and abs(logs["lwf_kl"]) < 1e-7
    perturb(policy)
    loss, logs = strategy.extra_loss(policy, batch, policy(batch))
    assert logs["lwf_kl"] > 1e-4 and loss.item() == pytest.approx(PAPER.lwf_coef * logs["lwf_kl"], rel=1e-5)
    assert strategy.model_bytes() > 0
    strategy.after_stage(1, policy, stages[1])
    assert strategy.teacher is None


def test_lwf_kl_ignores_padding():
    logits = torch.randn(2, 5, 6)
    teacher = logits.clone()
    teacher[:, 3:] += 10 * torch.randn(2, 2, 6)
    mask = torch.arange(5).unsqueeze(0) < torch.tensor([[3], [3]])
    assert lwf_kl(logits, teacher, mask).item() == pytest.approx(0.0, abs=1e-7)


# ---- merge -----------------------------------------------------------------------------------------------
def test_merge_gives_exactly_the_paper_interpolation():
    policy = make_policy("transformer", CFG)
    stages = make_stages("transformer")
    strategy = make_strategy("merge")
    start = {k: v.clone() for k, v in policy.state_dict().items()}
    run_stage(strategy, 0, policy, stages[0])
    assert all(torch.equal(v, start[k]) for k, v in policy.state_dict().items()), "stage 0 must not merge"
    strategy.before_stage(1, policy, stages[1])
    previous = {k: v.clone() for k, v in policy.state_dict().items()}
    perturb(policy, seed=1)
    current = {k: v.clone() for k, v in policy.state_dict().items()}
    strategy.after_stage(1, policy, stages[1])
    for key, value in policy.state_dict().items():
        if value.is_floating_point():
            expected = PAPER.merge_current * current[key] + PAPER.merge_previous * previous[key]
            assert torch.equal(value, expected), key
        else:
            assert torch.equal(value, current[key]), key


# ---- LoRA ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("arch", ["transformer", "bev", "llm"])
def test_lora_folding_leaves_outputs_unchanged_and_saves_as_plain_policy(arch, tmp_path):
    policy = make_policy(arch, CFG)
    plain_keys = set(policy.state_dict())
    stages = make_stages(arch)
    strategy = make_strategy("lora", arch=arch)
    assert (strategy.rank, strategy.alpha, strategy.dropout) == (PAPER.lora_rank, PAPER.lora_alpha, PAPER.lora_dropout)
    run_stage(strategy, 0, policy, stages[0])
    assert not strategy.adapting and set(policy.state_dict()) == plain_keys
    batch = first_batch(stages[1])
    with torch.no_grad():
        start = policy.eval()(batch)["logits"]
    strategy.before_stage(1, policy, stages[1])
    assert strategy.adapting
    trainable = [n for n, p in policy.named_parameters() if p.requires_grad]
    assert trainable and all("lora_" in n for n in trainable)
    with torch.no_grad():
        for name, p in policy.named_parameters():
            if "lora_B" in name:
                p.normal_(0, 0.1)  # a trained adapter; B starts at zero
    policy.eval()
    with torch.no_grad():
        adapted = policy(batch)["logits"]
    strategy.after_stage(1, policy, stages[1])
    assert not strategy.adapting
    assert set(policy.state_dict()) == plain_keys
    assert all(p.requires_grad for p in policy.parameters())
    with torch.no_grad():
        folded = policy(batch)["logits"]
    torch.testing.assert_close(folded, adapted, atol=1e-5, rtol=1e-4)
    assert not torch.allclose(start, folded), "the adapters must have changed the model"
    save_policy(tmp_path / "policy.pt", policy)
    loaded = load_policy(tmp_path / "policy.pt", arch).eval()
    with torch.no_grad():
        torch.testing.assert_close(loaded(batch)["logits"], folded)


def test_lora_trains_only_adapters_in_train_bc():
    policy = make_policy("transformer", CFG)
    stages = make_stages("transformer")
    strategy = make_strategy("lora", arch="transformer")
    run_stage(strategy, 0, policy, stages[0], steps=2)
    strategy.before_stage(1, policy, stages[1])
    frozen = {n: p.detach().clone() for n, p in policy.named_parameters() if not p.requires_grad}
    train_bc(policy, lambda: strategy.training_batches(stages[1], 4), steps=3, progress=False)
    assert all(torch.equal(p, frozen[n]) for n, p in policy.named_parameters() if n in frozen)
    before_fold = {n.replace("base_layer.", ""): p.detach().clone() for n, p in policy.named_parameters()
                   if "lora_" not in n}
    strategy.after_stage(1, policy, stages[1])
    changed = [n for n, p in policy.named_parameters() if not torch.equal(p, before_fold[n])]
    assert changed and all(n.endswith("weight") for n in changed)


def test_lora_refuses_rnn():
    with pytest.raises(StrategyError, match="method 'lora' does not support arch 'rnn'"):
        make_strategy("lora", arch="rnn")
    strategy = make_strategy("lora")
    with pytest.raises(StrategyError, match="does not support arch 'rnn'"):
        strategy.before_stage(0, make_policy("rnn", CFG), make_stages("rnn")[0])


# ---- C-Nav -----------------------------------------------------------------------------------------------
def cnav_after_first_stage(arch: str = "transformer", **options):
    policy = make_policy(arch, CFG).eval()
    stages = make_stages(arch)
    strategy = make_strategy("cnav", per_category=3, **options)
    run_stage(strategy, 0, policy, stages[0])
    return policy, stages, strategy


@pytest.mark.parametrize("distance", ["squared_l2", "l2"])
def test_kd_is_zero_at_the_start_of_a_stage_with_finite_gradients(distance):
    policy, stages, strategy = cnav_after_first_stage(kd_distance=distance, fr=False)
    strategy.before_stage(1, policy, stages[1])
    batch = first_batch(stages[1])
    out = policy(batch)
    loss, logs = strategy.extra_loss(policy, batch, out)
    assert logs["kd_loss"] == 0.0 and loss.item() == 0.0 and "fr_loss" not in logs
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in policy.parameters() if p.grad is not None)
    perturb(policy)
    out = policy(batch)
    _, logs = strategy.extra_loss(policy, batch, out)
    teacher = strategy.teacher(batch)
    expected = ((out["features"] - teacher) ** 2).sum(-1)
    expected = expected.sqrt() if distance == "l2" else expected
    assert logs["kd_loss"] == pytest.approx(expected[batch["mask"]].mean().item(), rel=1e-5)


def test_kd_distance_helpers():
    assert kd_distance_for_split("hm3d") == "l2" and kd_distance_for_split("mp3d") == "squared_l2"
    f = torch.ones(1, 3, 4)
    mask = torch.tensor([[True, True, False]])
    assert feature_distillation_loss(f, f + 1, mask).item() == pytest.approx(4.0)
    assert feature_distillation_loss(f, f + 1, mask, "l2").item() == pytest.approx(2.0)


def test_buffer_stores_encoder_features_of_the_stage():
    policy, stages, strategy = cnav_after_first_stage()
    entries = strategy.buffer.storage[: len(strategy.buffer)]
    by_id = {}
    for traj in stages[0].trajectories:
        with torch.no_grad():
            by_id[int(traj["traj_id"][0])] = (traj, policy.encode(traj.unsqueeze(0))[0])
    stored = torch.unique(entries["traj_id"]).tolist()
    assert len(stored) == strategy.buffer.num_trajectories()
    matched = 0
    for row in range(len(strategy.buffer)):
        t = int(entries["t"][row])
        candidates = [feats[t] for traj, feats in by_id.values() if t < feats.shape[0]
                      and int(traj["action"][t]) == int(entries["action"][row])
                      and torch.allclose(feats[t], entries["features"][row], atol=1e-5)]
        matched += bool(candidates)
    assert matched == len(strategy.buffer)
    assert set(entries["stage"].tolist()) == {0}
    assert set(entries["category"].tolist()) <= set(STAGE_GOALS[0])


def test_fr_loss_equals_bc_loss_on_the_stored_features():
    policy, stages, strategy = cnav_after_first_stage(kd=False)
    strategy.before_stage(1, policy, stages[1])
    batch = first_batch(stages[1])
    state = strategy.buffer_generator.get_state()
    loss, logs = strategy.extra_loss(policy, batch, policy(batch))
    assert "kd_loss" not in logs and loss.item() == pytest.approx(PAPER.lambda_fr * logs["fr_loss"], rel=1e-6)
    strategy.buffer_generator.set_state(state)
    replay = strategy.sample_replay(policy, batch["mask"].shape[0])
    assert replay.batch_size[0] == batch["mask"].shape[0]
    logits = policy.decode(replay["features"], {"mask": replay["mask"], "objectgoal": replay["category"],
                                                "action": replay["action"], "prev_action": replay["prev_action"]})
    expected = bc_loss(logits, replay["action"], replay["mask"])
    assert logs["fr_loss"] == pytest.approx(expected.item(), rel=1e-6)
    assert feature_replay_loss(policy, replay).item() == pytest.approx(expected.item(), rel=1e-6)


@pytest.mark.parametrize("arch", ["rnn", "bev", "llm"])
def test_fr_runs_on_every_arch(arch):
    policy, stages, strategy = cnav_after_first_stage(arch)
    strategy.before_stage(1, policy, stages[1])
    batch = first_batch(stages[1])
    loss, logs = strategy.extra_loss(policy, batch, policy(batch))
    assert math.isfinite(logs["fr_loss"]) and logs["fr_loss"] > 0 and logs["kd_loss"] == pytest.approx(0.0, abs=1e-6)
    loss.backward()


def test_cnav_fills_the_buffer_with_about_the_keyframe_fraction():
    _, stages, strategy = cnav_after_first_stage()
    frames_seen = strategy.buffer.writer.frames_seen
    counts = torch.bincount(torch.tensor([int(t["category"][0]) for t in stages[0].trajectories]))
    assert strategy.buffer.num_trajectories() == int(counts.clamp(max=3).sum())  # p = 3 per category
    assert len(strategy.buffer) == strategy.buffer.writer.frames_kept
    assert 0.25 <= strategy.retention_ratio() <= PAPER.keyframe_ratio
    assert strategy.memory_bytes() == strategy.buffer.nbytes() > 0
    assert strategy.memory_report()["buffer_bytes"] == strategy.memory_bytes()
    uniform = cnav_after_first_stage(ablations=("uniform",))[2]
    assert uniform.retention_ratio() == pytest.approx(PAPER.keyframe_ratio, abs=0.05)
    full = cnav_after_first_stage(ablations=("full",))[2]
    assert len(full.buffer) == full.buffer.writer.frames_seen
    capped = cnav_after_first_stage(retention=0.2)[2]
    assert capped.retention_ratio() <= 0.2
    uncapped = cnav_after_first_stage(retention=None)[2]
    assert uncapped.retention_ratio() >= strategy.retention_ratio()
    assert frames_seen == full.buffer.writer.frames_seen  # same trajectories drawn whatever the selector


def test_cnav_buffer_grows_across_stages():
    policy, stages, strategy = cnav_after_first_stage()
    first = len(strategy.buffer)
    run_stage(strategy, 1, policy, stages[1], steps=2)
    assert len(strategy.buffer) > first
    assert set(strategy.buffer.storage[: len(strategy.buffer)]["stage"].tolist()) == {0, 1}
    assert strategy.buffer.categories().tolist() == [0, 1, 2, 3]


def test_cnav_ablations():
    no_fr = cnav_after_first_stage(ablations=("no_fr",))[2]
    assert no_fr.buffer is None and no_fr.memory_bytes() == 0
    policy, stages, frozen = cnav_after_first_stage(ablations=("frozen_encoder",))
    frozen.before_stage(1, policy, stages[1])
    assert frozen.teacher is None and not frozen.uses_kd
    assert not any(p.requires_grad for p in policy.encoder.parameters())
    assert all(p.requires_grad for p in policy.decoder.parameters())
    batch = first_batch(stages[1])
    _, logs = frozen.extra_loss(policy, batch, policy(batch))
    assert set(logs) == {"fr_loss"}
    frozen.after_stage(1, policy, stages[1])
    assert all(p.requires_grad for p in policy.parameters())
    no_kd = make_strategy("cnav", ablations="no_kd,cluster")
    assert (no_kd.kd, no_kd.sampling, no_kd.ablations) == (False, "cluster", ("no_kd", "cluster"))


# ---- replay and joint ------------------------------------------------------------------------------------
def test_replay_keeps_p_per_category_and_mixes_them_in():
    arch = "transformer"
    trajs = (make_trajectories(arch, (0,), n=5, seed=1) + make_trajectories(arch, (1,), n=2, seed=2, first_id=5)
             + make_trajectories(arch, (2,), n=7, seed=3, first_id=7))
    stage0 = InMemoryStageData(trajs, seed=0)
    stage1 = InMemoryStageData(make_trajectories(arch, (3,), n=6, seed=4, first_id=100), seed=1)
    policy = make_policy(arch, CFG)
    strategy = make_strategy("replay", per_category=3)
    assert make_strategy("replay").per_category == PAPER.replay_per_category
    assert len(strategy.training_batches(stage0, 4)) == 4  # 14 trajectories, no memory yet
    run_stage(strategy, 0, policy, stage0)
    assert strategy.stored_per_category() == {0: 3, 1: 2, 2: 3}
    assert strategy.memory_bytes() == sum(int(t.bytes()) for t in strategy.memory) > 0
    assert strategy.memory_report()["raw_replay_bytes"] == strategy.memory_bytes()
    ids = {int(t["traj_id"][0]) for t in strategy.memory}
    assert ids <= {int(t["traj_id"][0]) for t in trajs}
    strategy.before_stage(1, policy, stage1)
    batches = strategy.training_batches(stage1, 4)
    assert len(batches) == 2 + 2  # 6 current trajectories + 8 stored ones, 4 per batch
    seen = [b for b in batches]
    assert len(seen) == 4
    goals = torch.cat([b["objectgoal"][b["mask"]] for b in seen]).unique().tolist()
    assert goals == [0, 1, 2, 3]
    train_bc(policy, lambda: strategy.training_batches(stage1, 4), epochs=1, progress=False)
    strategy.after_stage(1, policy, stage1)
    assert strategy.stored_per_category() == {0: 3, 1: 2, 2: 3, 3: 3}


def test_replay_checkpoint_refers_to_its_trajectories_and_restores_them(tmp_path):
    """Replay's checkpoint keeps which trajectories it stored, not their tensors: a loaded strategy reports the
    same memory, copies the same trajectories (bitwise, in order) out of `previous` at the next stage and saves
    the same references; earlier stages' data of other trajectories, or none, is one line; a checkpoint of the
    earlier format (the tensors) still loads."""
    arch = "transformer"
    stages = make_stages(arch)
    policy = make_policy(arch, CFG)
    strategy = make_strategy("replay", per_category=2)
    run_stage(strategy, 0, policy, stages[0])
    strategy.save(tmp_path / "s")
    state = torch.load(tmp_path / "s" / "state.pt", weights_only=True)
    assert "memory" not in state and len(state["memory_refs"]) == len(strategy.memory) == 4
    assert (tmp_path / "s" / "state.pt").stat().st_size < sum(int(t.bytes()) for t in strategy.memory)
    resumed = load_strategy(tmp_path / "s")
    assert resumed.memory_report() == strategy.memory_report() and resumed.memory == []
    assert resumed.stored_per_category() == strategy.stored_per_category()
    resumed.save(tmp_path / "again")  # saved before its memory is restored: the same references and bytes
    assert torch.load(tmp_path / "again" / "state.pt", weights_only=True)["memory_refs"] == state["memory_refs"]
    assert load_strategy(tmp_path / "again").memory_report() == strategy.memory_report()
    resumed.before_stage(1, policy, stages[1])
    assert len(resumed.memory) == len(strategy.memory)
    for a, b in zip(resumed.memory, strategy.memory, strict=True):
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a.keys())
    assert resumed.memory_refs == strategy.memory_refs and resumed.memory_report() == strategy.memory_report()

    other = InMemoryStageData(stages[1].trajectories, previous=[stages[1]], seed=1)
    with pytest.raises(StrategyError, match="is not the one the checkpoint stored"):
        load_strategy(tmp_path / "s").before_stage(1, policy, other)
    with pytest.raises(StrategyError, match="holds 2 stages, but this checkpoint completed 1"):
        load_strategy(tmp_path / "s").before_stage(1, policy, InMemoryStageData(
            stages[1].trajectories, previous=[stages[0], stages[0]], seed=1))
    alone = TrajectoryListWithoutPrevious(stages[1].trajectories)
    with pytest.raises(StrategyError, match="give stage data with `previous`"):
        load_strategy(tmp_path / "s").training_batches(alone, 4)

    strategy.memory_refs = None  # as if loaded from the earlier format: it saves the tensors
    strategy.save(tmp_path / "old")
    assert "memory" in torch.load(tmp_path / "old" / "state.pt", weights_only=True)
    old = load_strategy(tmp_path / "old")
    assert len(old.memory) == 4 and old.memory_refs is None
    assert all(torch.equal(a["action"], b["action"]) for a, b in zip(old.memory, strategy.memory, strict=True))


class TrajectoryListWithoutPrevious:
    """A `StageData` that cannot reach the earlier stages (no `previous`)."""

    def __init__(self, trajectories):
        self.trajectories = list(trajectories)

    def iter_trajectories(self):
        return iter(self.trajectories)

    def batches(self, batch_size):
        from agents.batches import TrajectoryBatches

        return TrajectoryBatches(self.trajectories, batch_size)


def test_joint_trains_on_all_stages_so_far():
    stages = make_stages("transformer")
    policy = make_policy("transformer", CFG)
    strategy = make_strategy("joint")
    assert len(strategy.training_batches(stages[0], 4)) == 2
    run_stage(strategy, 0, policy, stages[0], steps=2)
    strategy.before_stage(1, policy, stages[1])
    batches = list(strategy.training_batches(stages[1], 4))
    assert len(batches) == 4
    goals = torch.cat([b["objectgoal"][b["mask"]] for b in batches]).unique().tolist()
    assert goals == [0, 1, 2, 3]
    with pytest.raises(StrategyError, match="joint needs stage_data.previous"):
        strategy.training_batches(object(), 4)


# ---- all methods through train_bc, checkpoints and resume ------------------------------------------------
def _assert_same_state(a, b, path="state"):
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and torch.equal(a, b), path
    elif isinstance(a, dict):
        assert set(a) == set(b), path
        for key in a:
            _assert_same_state(a[key], b[key], f"{path}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_same_state(x, y, f"{path}[{i}]")
    else:
        assert a == b, path


@pytest.mark.parametrize("method", available_methods())  # installed plug-ins too
def test_each_method_trains_checkpoints_and_resumes(method, tmp_path):
    arch = "transformer"
    stages = make_stages(arch)
    options = {"per_category": 2} if method in ("replay", "cnav") else {}
    strategy = make_strategy(method, arch=arch, **options)
    policy = make_policy(arch, CFG)
    run_stage(strategy, 0, policy, stages[0], steps=2)
    save_policy(tmp_path / "policy.pt", policy)
    strategy.save(tmp_path / "strategy")
    strategy.save(tmp_path / "strategy")  # replacing an existing checkpoint
    resumed = load_strategy(tmp_path / "strategy")
    assert type(resumed) is type(strategy) and resumed.completed == [0]
    _assert_same_state(strategy.state_dict(), resumed.state_dict())
    assert resumed.memory_report() == strategy.memory_report()
    policy = load_policy(tmp_path / "policy.pt", arch)
    result = run_stage(resumed, 1, policy, stages[1], steps=3)
    keys = set(result["final"])
    expected = {"lwf": {"lwf_kl"}, "cnav": {"kd_loss", "fr_loss"}}.get(method, set())
    assert expected <= keys, keys
    assert all(math.isfinite(v) for v in result["final"].values())
    save_policy(tmp_path / "policy_1.pt", policy)
    load_policy(tmp_path / "policy_1.pt", arch)
    assert resumed.completed == [0, 1]


@pytest.mark.parametrize("method", available_methods())
def test_first_stage_of_every_method_is_plain_bc(method):
    """The claim behind `--first-stage-from`: a strategy whose `first_stage_is_plain_bc()` is true trains
    stage 0 to bitwise the weights of plain BC (same seed, same data); LoRA without first_stage_full does not."""
    arch = "transformer"
    options = {"per_category": 2} if method in ("replay", "cnav") else {}
    strategy = make_strategy(method, arch=arch, seed=3, **options)
    assert strategy.first_stage_is_plain_bc()

    def trained(with_strategy):
        torch.manual_seed(0)
        policy = make_policy(arch, CFG)
        stage = make_stages(arch)[0]
        if with_strategy is None:
            train_bc(policy, lambda: stage.batches(4), steps=3, progress=False)
        else:
            run_stage(with_strategy, 0, policy, stage, steps=3)
        return policy.state_dict()

    plain, via_strategy = trained(None), trained(strategy)
    assert all(torch.equal(plain[k], via_strategy[k]) for k in plain)
    if method == "lora":
        partial_lora = make_strategy("lora", arch=arch, first_stage_full=False)
        assert not partial_lora.first_stage_is_plain_bc()
        other = trained(partial_lora)
        assert not all(torch.equal(plain[k], other[k]) for k in plain)


def test_cnav_resumed_buffer_samples_the_same(tmp_path):
    policy, _, strategy = cnav_after_first_stage()
    strategy.save(tmp_path / "s")
    resumed = load_strategy(tmp_path / "s", scratch_dir=str(tmp_path / "scratch"))
    assert resumed.buffer.writer.selector.state_dict() == strategy.buffer.writer.selector.state_dict()
    a = strategy.sample_replay(policy, 5)
    b = resumed.sample_replay(policy, 5)
    for key in ("features", "action", "category", "t", "mask"):
        assert torch.equal(a[key], b[key]), key
    assert resumed.retention_ratio() == strategy.retention_ratio()


# ---- errors ----------------------------------------------------------------------------------------------
def test_registry_errors():
    with pytest.raises(StrategyError, match=r"^unknown method 'x' \(expected one of: finetune, lora, lwf, merge, "
                                            r"replay, cnav, joint\)$"):
        make_strategy("x")
    with pytest.raises(StrategyError, match=r"^unknown ablation 'no_x' \(expected one of: " + ", ".join(ABLATIONS)):
        make_strategy("cnav", ablations=("no_x",))
    with pytest.raises(StrategyError, match="ablations are only valid for method 'cnav', got method 'lwf'"):
        make_strategy("lwf", ablations=("no_kd",))
    with pytest.raises(StrategyError, match="conflicting ablations 'uniform' and 'cluster'"):
        make_strategy("cnav", ablations=("uniform", "cluster"))
    with pytest.raises(StrategyError, match="ablation 'no_kd' conflicts with option kd=True"):
        make_strategy("cnav", ablations=("no_kd",), kd=True)
    with pytest.raises(StrategyError, match=r"unknown option 'coeff' for method 'lwf' \(expected some of: coef, "):
        make_strategy("lwf", coeff=0.3)
    with pytest.raises(StrategyError, match="unknown sampling 'random'"):
        make_strategy("cnav", sampling="random")
    with pytest.raises(StrategyError, match="unknown kd distance 'l1'"):
        make_strategy("cnav", kd_distance="l1")
    with pytest.raises(StrategyError, match="merge weights must sum to 1"):
        make_strategy("merge", current=0.7, previous=0.4)
    with pytest.raises(ValueError, match="unknown arch 'rnnn'"):
        make_strategy("finetune", arch="rnnn")


def test_hook_order_and_state_errors(tmp_path):
    policy = make_policy("transformer", CFG)
    stage = make_stages("transformer")[0]
    strategy = make_strategy("finetune")
    with pytest.raises(StrategyError, match=r"before_stage\(1\) but the finetune strategy has completed stages "
                                            r"\[\] \(expected stage 0\)"):
        strategy.before_stage(1, policy, stage)
    strategy.before_stage(0, policy, stage)
    with pytest.raises(StrategyError, match="while stage 0 is still running"):
        strategy.before_stage(0, policy, stage)
    with pytest.raises(StrategyError, match="checkpoint after after_stage"):
        strategy.save(tmp_path / "s")
    strategy.after_stage(0, policy, stage)
    strategy.save(tmp_path / "s")
    with pytest.raises(StrategyError, match="method 'finetune' cannot load into 'merge'"):
        make_strategy("merge").load(tmp_path / "s")
    replay = make_strategy("replay", per_category=2)
    replay.save(tmp_path / "r")
    with pytest.raises(StrategyError, match=r"saved with other options: per_category=2 \(here 3\)"):
        make_strategy("replay", per_category=3).load(tmp_path / "r")
    with pytest.raises(StrategyError, match="not found"):
        load_strategy(tmp_path / "missing")


def test_strategy_options_are_recorded():
    strategy = make_strategy("cnav", ablations=("no_kd",), per_category=4, retention=0.3)
    assert isinstance(strategy, CNavStrategy)
    options = strategy.options()
    assert options["kd"] is False and options["per_category"] == 4 and options["retention"] == 0.3
    assert options["lambda_kd"] == PAPER.lambda_kd and options["lambda_fr"] == PAPER.lambda_fr


def test_length_buckets_cover_every_trajectory_once_and_pad_less():
    from agents.batches import TrajectoryBatches

    lengths = torch.randint(5, 300, (256,), generator=torch.Generator().manual_seed(1)).tolist()
    trajectories = [TensorDict({"id": torch.full((n,), i)}, batch_size=[n]) for i, n in enumerate(lengths)]

    def epoch(buckets: int) -> tuple[list[int], int]:
        batches = TrajectoryBatches(trajectories, 16, generator=torch.Generator().manual_seed(0),
                                    length_buckets=buckets)
        ids, padded = [], 0
        for batch in batches:
            ids += batch["id"][:, 0].tolist()
            padded += int((~batch["mask"]).sum())
        return ids, padded

    plain_ids, plain_pad = epoch(0)
    bucket_ids, bucket_pad = epoch(8)
    assert sorted(plain_ids) == sorted(bucket_ids) == list(range(256))  # one pass over every trajectory
    assert bucket_pad < plain_pad / 3  # sorting within groups of 8 batches removes most of the padding
    assert bucket_ids != sorted(bucket_ids, key=lambda i: lengths[i])  # batches still come in random order
    with pytest.raises(ValueError, match="length_buckets must be >= 0"):
        TrajectoryBatches(trajectories, 16, length_buckets=-1)

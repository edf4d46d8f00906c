"""Goal cues: the frozen goal detector (fit, save/load with hash checks) and the encoder part it feeds."""

from __future__ import annotations

import json

import pytest
import torch
import torch.nn.functional as F
from test_agents_backbones import SMALL  # the tests' small backbone shape
from tiny_models import random_heads

from agents.backbones import BackboneError, FrozenBackbones, save_backbones, small_backbones
from agents.bc import load_policy, save_policy
from agents.goal_cues import (
    CUE_DIM,
    DETECTOR_MANIFEST,
    DETECTOR_WEIGHTS,
    DISTANCE_SCALE,
    GoalDetector,
    fit_goal_detector,
    load_goal_detector,
    save_goal_detector,
)
from agents.policy import PolicyConfig
from agents.probe import detector_auroc
from agents.registry import ARCHS, load_goal_cues, make_policy
from agents.synthetic import random_batch
from cnav_sapien.constants import CATEGORIES, NUM_CATEGORIES

pytestmark = pytest.mark.usefixtures("one_thread")


class MeanColour(torch.nn.Module):
    """A stand-in backbone: the mean of each channel, times 10 (features a linear probe separates)."""

    def __init__(self, channels: int):
        super().__init__()
        self.out_dim = channels
        self.scale = torch.nn.Parameter(torch.full((), 10.0))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.float().mean(dim=(1, 2)) / 255.0 * self.scale


def coloured_frames(n: int, seed: int = 0) -> dict[str, torch.Tensor]:
    """Half the frames red (category 0 visible 2 m away, left half), half blue (category 1, 4 m, right half)."""
    g = torch.Generator().manual_seed(seed)
    red = torch.rand(n, generator=g) < 0.5
    rgb = torch.zeros(n, 32, 32, 3, dtype=torch.uint8)
    rgb[red, :, :16, 0] = 255
    rgb[~red, :, 16:, 2] = 255
    rgb = (rgb.float() + torch.rand(n, 32, 32, 3, generator=g) * 30).to(torch.uint8)
    visible = torch.zeros(n, NUM_CATEGORIES, dtype=torch.bool)
    visible[red, 0], visible[~red, 1] = True, True
    distance = torch.full((n, NUM_CATEGORIES), float("nan"))
    distance[red, 0], distance[~red, 1] = 2.0, 4.0
    columns = torch.zeros(n, NUM_CATEGORIES, 4, dtype=torch.bool)
    columns[red, 0, :2], columns[~red, 1, 2:] = True, True
    return {"rgb": rgb, "depth": torch.full((n, 32, 32, 1), 3.0, dtype=torch.float16), "visible": visible,
            "distance": distance, "columns": columns, "house_seed": torch.zeros(n, dtype=torch.int64)}


def test_cue_vector_is_the_goal_rows_of_the_heads():
    det = GoalDetector(rgb_dim=3, depth_dim=2).load_heads(random_heads(3, 2))
    rgb, depth = torch.randn(5, 3), torch.randn(5, 2)
    goal = torch.tensor([0, 4, 4, 20, 7])
    cues = det.cue_vector(rgb, depth, goal)
    assert cues.shape == (5, CUE_DIM)
    joint = torch.cat([F.relu(rgb), F.relu(depth)], dim=-1)
    for i, c in enumerate(goal.tolist()):
        vis = torch.sigmoid(joint[i] @ det.visible_weight[c] + det.visible_bias[c])
        dist = ((joint[i] @ det.distance_weight[c] + det.distance_bias[c]) / DISTANCE_SCALE).clamp(0, 2)
        bands = torch.sigmoid(det.bands_weight[4 * c:4 * c + 4] @ joint[i] + det.bands_bias[4 * c:4 * c + 4])
        torch.testing.assert_close(cues[i], torch.cat([vis[None], dist[None], bands]))


def test_from_heads_answers_as_the_policy_s_detector():
    """The frontier agent's detector (`from_heads`, the heads' own shapes) gives the cues of a detector built
    with the policy's [rgb, depth] split, on the joint features."""
    heads = random_heads(3, 2)
    split, whole = GoalDetector(rgb_dim=3, depth_dim=2).load_heads(heads), GoalDetector.from_heads(heads)
    assert bool(whole.fitted) and whole.columns == split.columns
    rgb, depth = torch.randn(4, 3), torch.randn(4, 2)
    goal = torch.tensor([0, 1, 5, 19])
    torch.testing.assert_close(whole.cue_vector(torch.cat([rgb, depth], dim=-1), torch.zeros(4, 0), goal),
                               split.cue_vector(rgb, depth, goal))


def test_unfitted_detector_refuses_to_answer():
    with pytest.raises(BackboneError, match="not loaded"):
        GoalDetector(3, 2).cue_vector(torch.zeros(1, 3), torch.zeros(1, 2), torch.zeros(1, dtype=torch.long))
    with pytest.raises(BackboneError, match="shape"):
        GoalDetector(3, 2).load_heads(random_heads(4, 2))


def test_fit_learns_a_separable_detector_without_touching_the_backbones():
    torch.manual_seed(0)
    backbones = FrozenBackbones(MeanColour(3), MeanColour(1), kind="stub")
    before = {k: v.clone() for k, v in backbones.state_dict().items()}
    detector, summary = fit_goal_detector(backbones, coloured_frames(256), epochs=60, batch_size=64, lr=3e-2,
                                          val_frames=coloured_frames(64, seed=1), progress=False)
    assert all(torch.equal(before[k], v) for k, v in backbones.state_dict().items())
    val = summary["validation"]
    assert val["visible_precision"] > 0.9 and val["visible_recall"] > 0.9, val
    assert val["distance_mae_m"] < 0.75, val
    frames = coloured_frames(8, seed=2)
    rgb, depth = backbones.encode_frames(frames["rgb"], frames["depth"].float())
    red = frames["visible"][:, 0]
    cues_red_goal = detector.cue_vector(rgb, depth, torch.zeros(8, dtype=torch.long))
    assert (cues_red_goal[red, 0] > 0.5).all() and (cues_red_goal[~red, 0] < 0.5).all()
    # the probe's score of a fitted detector (scripts/probe_backbones.py --detectors): the two categories the
    # frames show are separated, the others have no positives and are left out
    auroc = detector_auroc(backbones, detector, coloured_frames(64, seed=3))
    assert set(auroc) == {CATEGORIES[0], CATEGORIES[1]} and min(auroc.values()) > 0.95, auroc


def test_save_load_and_hash_checks(tmp_path):
    torch.manual_seed(0)
    save_backbones(tmp_path / "bb", small_backbones(SMALL))
    with pytest.raises(BackboneError, match="no goal detector.*fit_goal_detector"):
        load_goal_detector(tmp_path / "bb")
    heads = random_heads(SMALL.rgb_dim, SMALL.depth_dim)
    save_goal_detector(tmp_path / "bb", GoalDetector(SMALL.rgb_dim, SMALL.depth_dim).load_heads(heads),
                       data_seeds=[2000000], fit={"epochs": 1})
    loaded = load_goal_detector(tmp_path / "bb")
    assert set(loaded) == set(heads) and all(torch.equal(loaded[k], heads[k]) for k in heads)
    assert json.loads((tmp_path / "bb" / DETECTOR_MANIFEST).read_text())["data_seeds"] == [2000000]
    # other backbone weights in the same folder: the detector does not fit them
    save_backbones(tmp_path / "bb", small_backbones(SMALL))
    with pytest.raises(BackboneError, match="fitted to other backbone weights"):
        load_goal_detector(tmp_path / "bb")
    save_goal_detector(tmp_path / "bb", GoalDetector(SMALL.rgb_dim, SMALL.depth_dim).load_heads(heads))
    (tmp_path / "bb" / DETECTOR_WEIGHTS).write_bytes(b"not a detector")
    with pytest.raises(BackboneError, match="does not match"):
        load_goal_detector(tmp_path / "bb")


@pytest.mark.parametrize("arch", ARCHS)
def test_policy_with_goal_cues_steps_like_its_forward_and_keeps_them_in_checkpoints(arch, tmp_path):
    torch.manual_seed(0)
    config = PolicyConfig(rgb_dim=16, depth_dim=8, goal_cues=True, rnn_hidden=32)
    policy = make_policy(arch, config).eval()
    batch = random_batch(arch, config, batch_size=2, steps=5, seed=1)
    with pytest.raises(BackboneError, match="not loaded"):
        policy(batch)
    policy.encoder.goal_detector.load_heads(random_heads(16, 8))
    assert policy.encoder.parts["goal_cues"] == config.goal_cues_dim
    assert policy.feature_dim == make_policy(arch, PolicyConfig(rgb_dim=16, depth_dim=8, rnn_hidden=32)).feature_dim \
        + config.goal_cues_dim
    assert not any("goal_detector" in name for name, _ in policy.named_parameters())  # frozen: buffers only
    with torch.no_grad():
        seq = policy(batch)["logits"]
        state = policy.initial_state(2)
        steps = []
        for t in range(5):
            logits, state = policy.act(batch[:, t], state)
            steps.append(logits)
    torch.testing.assert_close(torch.stack(steps, dim=1), seq, rtol=0, atol=2e-5)
    # the cues answer for the goal: another goal changes the features even where the goal embedding cannot
    other = batch.clone()
    other["objectgoal"] = (batch["objectgoal"] + 1) % NUM_CATEGORIES
    cue_part = slice(policy.feature_dim - config.goal_cues_dim, policy.feature_dim)
    with torch.no_grad():
        assert (policy.encode(batch)[..., cue_part] - policy.encode(other)[..., cue_part]).abs().max() > 1e-4
    save_policy(tmp_path / "p.pt", policy)
    restored = load_policy(tmp_path / "p.pt", arch).eval()
    with torch.no_grad():
        torch.testing.assert_close(restored(batch)["logits"], seq)


def test_load_goal_cues_from_a_backbones_folder(tmp_path):
    torch.manual_seed(0)
    save_backbones(tmp_path, small_backbones(SMALL))
    heads = random_heads(SMALL.rgb_dim, SMALL.depth_dim)
    save_goal_detector(tmp_path, GoalDetector(SMALL.rgb_dim, SMALL.depth_dim).load_heads(heads))
    policy = make_policy("rnn", PolicyConfig(rgb_dim=SMALL.rgb_dim, depth_dim=SMALL.depth_dim, goal_cues=True,
                                            rnn_hidden=16))
    load_goal_cues(policy, tmp_path)
    assert bool(policy.encoder.goal_detector.fitted)
    assert torch.equal(policy.encoder.goal_detector.visible_weight, heads["visible_weight"])
    plain = make_policy("rnn", PolicyConfig(rgb_dim=SMALL.rgb_dim, depth_dim=SMALL.depth_dim, rnn_hidden=16))
    assert load_goal_cues(plain, tmp_path) is plain and plain.encoder.goal_detector is None


def test_runs_ask_for_the_detector_before_any_work(tmp_path):
    from agents.config import PolicyOptions
    from agents.single_stage import SingleStageConfig
    from agents.training import goal_detector_for

    overrides = PolicyOptions(goal_cues=True).policy_overrides()
    assert overrides == {"goal_cues": True}
    save_backbones(tmp_path, small_backbones(SMALL))
    cfg = SingleStageConfig(arch="rnn", backbones=str(tmp_path), policy_overrides=overrides)
    with pytest.raises(BackboneError, match="no goal detector"):
        goal_detector_for(cfg)
    assert goal_detector_for(SingleStageConfig(arch="rnn", backbones=str(tmp_path))) is None


def test_detector_of_one_efficientnet_layout_is_refused_by_another(tmp_path):
    """Same weights (package RGB, same depth CNN), another pooling: the detector's identity no longer fits."""
    from test_agents_backbones import _efficientnet

    bb = _efficientnet()
    save_backbones(tmp_path, bb)
    heads = random_heads(bb.rgb_dim, bb.depth_dim)
    save_goal_detector(tmp_path, GoalDetector(bb.rgb_dim, bb.depth_dim).load_heads(heads))
    assert set(load_goal_detector(tmp_path)) == set(heads)
    save_backbones(tmp_path, _efficientnet(pool_grid=(2, 2)))
    with pytest.raises(BackboneError, match="fitted to other backbone weights"):
        load_goal_detector(tmp_path)

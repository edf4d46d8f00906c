"""LOF (paper eq. 3-5) against scikit-learn, keyframe selection, and the selection strategies."""

from __future__ import annotations

import doctest
import math
import warnings

import numpy as np
import pytest
import torch
from sklearn.neighbors import LocalOutlierFactor

from continual import keyframes, lof
from continual.keyframes import (
    SELECTORS,
    ClusterSelector,
    FullSelector,
    LOFSelector,
    UniformSelector,
    make_selector,
    select_cluster,
    select_uniform,
)
from continual.lof import cosine_distances, lof_scores, retention_budget, select_keyframes


def sklearn_lof(features: torch.Tensor, k: int) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # n_neighbors > n_samples and duplicate warnings
        model = LocalOutlierFactor(n_neighbors=k, metric="cosine").fit(features.double().numpy())
    return -model.negative_outlier_factor_


def tied_neighbourhoods(features: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Frames whose k-distance neighbourhood has ties at the boundary, and every frame whose LOF they touch."""
    dist = cosine_distances(features)
    dist.fill_diagonal_(math.inf)
    k = min(k, features.shape[0] - 1)
    k_dist = dist.topk(k, largest=False).values[:, -1]
    neigh = dist <= k_dist.unsqueeze(1) + 1e-10
    tied = neigh.sum(1) > k
    return tied, tied | (neigh & tied.unsqueeze(0)).any(1)


def random_features(length: int, dim: int, seed: int = 0) -> torch.Tensor:
    return torch.randn(length, dim, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def test_defaults_match_paper_constants():
    from agents.hyperparams import PAPER

    assert lof.DEFAULT_LOF_K == PAPER.lof_k
    assert lof.DEFAULT_LOF_THRESHOLD == PAPER.lof_threshold
    assert lof.DEFAULT_KEYFRAME_RATIO == PAPER.keyframe_ratio
    assert LOFSelector().k == PAPER.lof_k and LOFSelector().threshold == PAPER.lof_threshold
    assert LOFSelector().max_ratio == PAPER.keyframe_ratio  # "samples 50 % of each trajectory" (appendix)
    assert UniformSelector().ratio == ClusterSelector().ratio == PAPER.keyframe_ratio


@pytest.mark.parametrize(
    ("length", "dim", "k"), [(50, 16, 5), (120, 64, 20), (300, 1024, 20), (21, 8, 20), (10, 4, 20), (3, 4, 20)]
)
def test_lof_matches_sklearn_on_random_features(length, dim, k):
    features = random_features(length, dim, seed=length)
    np.testing.assert_allclose(lof_scores(features, k).numpy(), sklearn_lof(features, k), rtol=1e-9, atol=1e-12)


def test_lof_matches_sklearn_on_float32_input():
    features = random_features(200, 512).float()
    scores = lof_scores(features, 20)
    assert scores.dtype == torch.float64
    np.testing.assert_allclose(scores.numpy(), sklearn_lof(features, 20), rtol=1e-6)


@pytest.mark.parametrize("k", [3, 5, 9])
def test_lof_matches_sklearn_with_duplicate_pairs(k):
    # every frame appears twice, so neighbours come in equidistant pairs; with odd k no pair straddles d_k
    base = random_features(40, 8, seed=k)
    features = torch.cat([base, base])[torch.randperm(80, generator=torch.Generator().manual_seed(k))]
    tied, _ = tied_neighbourhoods(features, k)
    assert not tied.any()
    np.testing.assert_allclose(lof_scores(features, k).numpy(), sklearn_lof(features, k), rtol=1e-9)


@pytest.mark.parametrize(("copies", "k"), [(12, 5), (5, 4), (4, 4), (30, 20)])
def test_lof_differs_from_sklearn_only_where_neighbourhoods_tie(copies, k):
    features = random_features(60, 8, seed=copies)
    features[:copies] = features[0]  # a stationary agent: the same frame repeated
    ours, theirs = lof_scores(features, k).numpy(), sklearn_lof(features, k)
    tied, affected = tied_neighbourhoods(features, k)
    assert tied[:copies].all() == (copies - 1 > k)
    np.testing.assert_allclose(ours[~affected.numpy()], theirs[~affected.numpy()], rtol=1e-9)
    assert np.isfinite(ours).all()
    if copies - 1 >= k:  # k or more duplicates: zero reachability, sklearn's 1e-10 guard, LOF 1 either way
        np.testing.assert_allclose(ours[:copies], 1.0, rtol=1e-5)
        np.testing.assert_allclose(theirs[:copies], 1.0, rtol=1e-5)


def test_lof_does_not_depend_on_frame_order():
    features = random_features(80, 8)
    features[10:20] = features[10]
    perm = torch.randperm(80, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(lof_scores(features[perm], 5), lof_scores(features, 5)[perm])


def test_lof_zero_vector_matches_sklearn():
    features = random_features(30, 6)
    features[7] = 0.0  # at cosine distance 1 from every frame: all of them tie
    ours, theirs = lof_scores(features, 5).numpy(), sklearn_lof(features, 5)
    tied, affected = tied_neighbourhoods(features, 5)
    assert tied[7] and np.isfinite(ours).all()
    np.testing.assert_allclose(ours[~affected.numpy()], theirs[~affected.numpy()], rtol=1e-9)
    np.testing.assert_allclose(lof_scores(features, 29).numpy(), sklearn_lof(features, 29), rtol=1e-9)


def test_lof_short_trajectories():
    assert lof_scores(torch.zeros(0, 4)).shape == (0,)
    torch.testing.assert_close(lof_scores(torch.randn(1, 4)), torch.ones(1, dtype=torch.float64))
    torch.testing.assert_close(lof_scores(torch.randn(2, 4)), torch.ones(2, dtype=torch.float64))
    features = random_features(8, 4)  # L <= k: k = L - 1, as sklearn
    torch.testing.assert_close(lof_scores(features, 20), lof_scores(features, 7))


def test_lof_rejects_bad_input():
    with pytest.raises(ValueError, match="shape"):
        lof_scores(torch.randn(10))
    with pytest.raises(ValueError, match="NaN"):
        lof_scores(torch.tensor([[1.0, float("nan")], [1.0, 0.0], [0.0, 1.0]]))
    with pytest.raises(TypeError, match="floating"):
        lof_scores(torch.ones(5, 3, dtype=torch.long))
    with pytest.raises(ValueError, match="k must be"):
        lof_scores(torch.randn(5, 3), k=0)


def test_lof_on_a_long_high_dimensional_trajectory():
    features = torch.randn(500, 1024)
    scores = lof_scores(features, 20)
    assert scores.shape == (500,) and torch.isfinite(scores).all()


def test_select_keyframes_keeps_frames_with_lof_above_one():
    features = random_features(150, 32)
    scores = lof_scores(features, 20)
    keep = select_keyframes(features, 20)
    assert keep.dtype == torch.long
    assert torch.equal(keep, torch.nonzero(scores > 1.0).squeeze(1))
    assert 0 < keep.numel() < 150
    assert torch.equal(select_keyframes(features, 20, threshold=1.2), torch.nonzero(scores > 1.2).squeeze(1))


@pytest.mark.parametrize("ratio", [0.05, 0.2, 0.5, 1.0])
def test_select_keyframes_budget_cap(ratio):
    features = random_features(101, 16)
    scores = lof_scores(features, 20)
    budget = retention_budget(101, ratio)
    capped = select_keyframes(features, 20, max_ratio=ratio)
    uncapped = select_keyframes(features, 20)
    assert capped.numel() == min(budget, uncapped.numel())
    assert set(capped.tolist()) <= set(uncapped.tolist())
    assert torch.equal(capped, capped.sort().values)
    if capped.numel() < uncapped.numel():  # the kept ones are the highest LOF
        dropped = sorted(set(uncapped.tolist()) - set(capped.tolist()))
        assert scores[capped].min() >= scores[dropped].max()
    exact = select_keyframes(features, 20, threshold=-math.inf, max_ratio=ratio)
    assert exact.numel() == budget
    assert torch.equal(exact, torch.sort(torch.argsort(scores, descending=True, stable=True)[:budget]).values)


def test_select_keyframes_short_trajectories_keep_all():
    for length in (0, 1, 2):
        assert torch.equal(select_keyframes(torch.randn(length, 4)), torch.arange(length))
    assert torch.equal(select_keyframes(torch.randn(2, 4), max_ratio=0.5), torch.tensor([0]))
    assert select_keyframes(torch.randn(3, 4), k=20).numel() <= 3


def test_retention_budget():
    assert [retention_budget(n, 0.5) for n in (0, 1, 2, 3, 10, 11)] == [0, 1, 1, 1, 5, 5]
    assert retention_budget(100, 0.29) == 29 and retention_budget(10, 0.7) == 7
    assert retention_budget(5, 0.01) == 1 and retention_budget(5, 1.0) == 5
    for bad in (0.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="retention ratio"):
            retention_budget(10, bad)


def test_full_selector():
    assert torch.equal(FullSelector()(torch.zeros(7, 0)), torch.arange(7))


@pytest.mark.parametrize("length", [1, 2, 5, 10, 37, 500])
@pytest.mark.parametrize("ratio", [0.1, 0.25, 0.5, 1.0])
def test_uniform_selector(length, ratio):
    keep = UniformSelector(ratio=ratio)(torch.zeros(length, 0))
    assert keep.numel() == retention_budget(length, ratio)
    assert torch.equal(keep, keep.unique())
    assert keep[0] == 0
    if keep.numel() > 1:
        assert keep[-1] == length - 1
        gaps = keep.diff()
        assert gaps.max() - gaps.min() <= 1


def test_uniform_example_spacing():
    assert select_uniform(torch.zeros(10, 0), 0.5).tolist() == [0, 2, 5, 7, 9]


def test_lof_selector_is_select_keyframes():
    features = random_features(90, 16)
    assert torch.equal(LOFSelector()(features), select_keyframes(features, max_ratio=0.5))
    assert torch.equal(LOFSelector(max_ratio=None)(features), select_keyframes(features))
    assert torch.equal(LOFSelector(k=5, max_ratio=0.1)(features), select_keyframes(features, 5, max_ratio=0.1))


def test_the_default_lof_selector_keeps_at_most_half_of_each_trajectory():
    """`selector="lof"` is the paper's selection, LOF > 1 capped at 50 %: on random features LOF > 1 alone
    keeps more than half of the frames (the cap binds), with it exactly half."""
    from agents.hyperparams import PAPER
    from continual.feature_buffer import FeatureBuffer

    kept, uncapped = [], []
    for seed in range(4):
        features = random_features(120, 32, seed=seed)
        kept.append(make_selector("lof")(features).numel())
        uncapped.append(make_selector("lof", max_ratio=None)(features).numel())
    assert sum(uncapped) > 0.5 * 4 * 120 and kept == [int(PAPER.keyframe_ratio * 120)] * 4
    buffer = FeatureBuffer(max_size=1000)
    assert buffer.writer.selector.state_dict() == {"k": 20, "threshold": 1.0, "max_ratio": 0.5}


@pytest.mark.parametrize("length", [3, 10, 64, 200])
def test_cluster_selector_count_and_distinct(length):
    keep = ClusterSelector(ratio=0.5)(random_features(length, 16))
    assert keep.numel() == retention_budget(length, 0.5)
    assert torch.equal(keep, keep.unique())


def test_cluster_selector_picks_one_frame_per_cluster():
    gen = torch.Generator().manual_seed(0)
    centres = torch.randn(5, 16, generator=gen)
    features = centres.repeat_interleave(8, 0) + 0.01 * torch.randn(40, 16, generator=gen)
    keep = select_cluster(features, 5 / 40)
    assert sorted((keep // 8).tolist()) == [0, 1, 2, 3, 4]


def test_cluster_selector_deterministic_and_handles_duplicates():
    features = random_features(60, 8)
    assert torch.equal(select_cluster(features, 0.3, seed=3), select_cluster(features, 0.3, seed=3))
    repeated = random_features(4, 8).repeat_interleave(5, 0)
    keep = select_cluster(repeated, 0.5)
    assert keep.numel() == 10 and torch.equal(keep, keep.unique())
    assert set((keep // 5).tolist()) == {0, 1, 2, 3}
    assert select_cluster(torch.ones(6, 3), 0.5).numel() == 3


def test_registry_and_unknown_name():
    assert list(SELECTORS) == ["full", "uniform", "lof", "cluster"]
    assert isinstance(make_selector("lof", max_ratio=0.5), LOFSelector)
    with pytest.raises(ValueError) as err:
        make_selector("x")
    assert str(err.value) == "unknown sampling 'x' (expected one of: full, uniform, lof, cluster)"
    with pytest.raises(TypeError):
        make_selector("uniform", k=3)


@pytest.mark.parametrize(
    "selector", [FullSelector(), UniformSelector(ratio=0.3), LOFSelector(k=7, max_ratio=0.2), ClusterSelector(seed=4)]
)
def test_selector_state_dict_round_trip(selector):
    rebuilt = make_selector(selector.name, **selector.state_dict())
    assert rebuilt.state_dict() == selector.state_dict()
    fresh = SELECTORS[selector.name]()
    fresh.load_state_dict(selector.state_dict())
    assert fresh.state_dict() == selector.state_dict()
    with pytest.raises(KeyError, match="unknown"):
        fresh.load_state_dict({"nope": 1})


def test_invalid_selector_settings():
    with pytest.raises(ValueError, match="retention ratio"):
        UniformSelector(ratio=0.0)
    with pytest.raises(ValueError, match="retention ratio"):
        LOFSelector(max_ratio=2.0)
    with pytest.raises(ValueError, match="k must be"):
        LOFSelector(k=0)


@pytest.mark.parametrize("module", [lof, keyframes])
def test_docstring_examples(module):
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0

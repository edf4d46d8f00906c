"""Local Outlier Factor keyframe selection (C-Nav, "Adaptive Experience Selection", eq. 3-5).

Frames of one trajectory are points in a frozen visual feature space; frames whose LOF exceeds a threshold
(1 in the paper) are keyframes. Everything is vectorised over the ``L x L`` cosine-distance matrix of one
trajectory, so a 500-frame, 1024-d trajectory takes a few milliseconds on a CPU.

Definitions (the paper's, which are Breunig et al.'s):

* ``d(i, j) = 1 - cos(v_i, v_j)`` (eq. 3); a zero vector is at distance 1 from everything.
* ``d_k(i)``: distance from ``i`` to its ``k``-th nearest other frame.
* ``N_k(i) = {j != i : d(i, j) <= d_k(i)}``: the ``k``-distance neighbourhood. With ties at ``d_k(i)`` it
  holds *more* than ``k`` frames.
* ``reach_k(i, j) = max(d_k(j), d(i, j))``.
* ``LRD_k(i) = 1 / mean_{j in N_k(i)} reach_k(i, j)`` (eq. 4).
* ``LOF_k(i) = mean_{j in N_k(i)} LRD_k(j) / LRD_k(i)`` (eq. 5).

Agreement with scikit-learn: ``lof_scores(x, k)`` equals ``-LocalOutlierFactor(n_neighbors=k,
metric="cosine").fit(x).negative_outlier_factor_`` to float precision, including the guard sklearn adds
(``LRD = 1 / (mean + 1e-10)``, so a frame with more than ``k`` exact duplicates has a finite LRD and a cluster
of duplicates has LOF 1). The only difference: when several frames tie at ``d_k(i)``, sklearn keeps exactly
``k`` of them (whichever its partial sort puts first) while ``N_k(i)`` here keeps all of them, as eq. 4-5
define it. That changes the LOF of ``i`` and of the frames whose neighbourhood contains ``i``; it cannot
happen with continuous features, only with repeated frames. The result here does not depend on frame order.

Short trajectories: with ``L <= k`` the neighbourhood size is ``k = L - 1`` (sklearn does the same); with
``L <= 2`` LOF is uninformative (``L = 2`` gives exactly 1, ``L = 1`` is defined as 1) and
:func:`select_keyframes` keeps every frame, subject only to the budget cap.

This module depends on torch alone. Its defaults equal ``agents.hyperparams.PAPER`` (``lof_k``,
``lof_threshold``, ``keyframe_ratio``), which a test asserts; they are repeated here so the module works in
any torchrl project.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

DEFAULT_LOF_K = 20
DEFAULT_LOF_THRESHOLD = 1.0
DEFAULT_KEYFRAME_RATIO = 0.5

# sklearn's guard against a zero mean reachability distance (more than k exact duplicates)
_LRD_EPS = 1e-10
# distances closer than this to d_k(i) count as ties: duplicate frames differ by rounding noise only
_TIE_ATOL = 1e-10

__all__ = [
    "DEFAULT_KEYFRAME_RATIO",
    "DEFAULT_LOF_K",
    "DEFAULT_LOF_THRESHOLD",
    "cosine_distances",
    "lof_scores",
    "retention_budget",
    "select_keyframes",
]


def _check_features(features: Tensor) -> None:
    if features.ndim != 2:
        raise ValueError(f"features must have shape [L, D], got {tuple(features.shape)}")
    if not features.is_floating_point():
        raise TypeError(f"features must be floating point, got {features.dtype}")
    if not bool(torch.isfinite(features).all()):
        raise ValueError("features contain NaN or inf")


def cosine_distances(features: Tensor) -> Tensor:
    """Pairwise cosine distances ``1 - cos`` (eq. 3) of the rows of ``features``, in float64.

    Clipped to ``[0, 2]`` with a zero diagonal; an all-zero row has cosine similarity 0 with every row
    (distance 1), as in ``sklearn.metrics.pairwise.cosine_distances``.

    Args:
        features (Tensor): ``[L, D]`` floating-point features.

    Returns:
        ``[L, L]`` float64 tensor.

    Examples:
        >>> import torch
        >>> from continual.lof import cosine_distances
        >>> cosine_distances(torch.tensor([[1.0, 0.0], [0.0, 2.0], [-3.0, 0.0]]))
        tensor([[0., 1., 2.],
                [1., 0., 1.],
                [2., 1., 0.]], dtype=torch.float64)
    """
    _check_features(features)
    unit = torch.nn.functional.normalize(features.to(torch.float64), dim=1)
    dist = (1.0 - unit @ unit.T).clamp_(0.0, 2.0)
    dist.fill_diagonal_(0.0)
    return dist


def lof_scores(features: Tensor, k: int = DEFAULT_LOF_K) -> Tensor:
    """LOF of every frame of one trajectory under cosine distance (eq. 3-5).

    Args:
        features (Tensor): ``[L, D]`` floating-point features of one trajectory (frozen visual features in
            C-Nav), in any order; the result does not depend on it.
        k (int, optional): neighbourhood size; ``L - 1`` is used when ``L <= k``. Defaults to 20.

    Returns:
        ``[L]`` float64 tensor of LOF values (about 1 inside a cluster, larger for outliers).

    Examples:
        >>> import torch
        >>> from continual.lof import lof_scores
        >>> x = torch.tensor([[1.0, 0.00], [1.0, 0.01], [1.0, 0.02], [1.0, 0.03], [0.0, 1.0]])
        >>> scores = lof_scores(x, k=2)
        >>> scores.argmax().item(), bool(scores[-1] > 1)
        (4, True)
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    dist = cosine_distances(features)
    length = dist.shape[0]
    if length <= 2:
        return torch.ones(length, dtype=torch.float64, device=features.device)
    k = min(k, length - 1)
    dist.fill_diagonal_(math.inf)
    k_dist = dist.topk(k, dim=1, largest=False).values[:, -1]
    neigh = dist <= (k_dist + _TIE_ATOL).unsqueeze(1)
    n_neigh = neigh.sum(1).to(torch.float64)
    reach = torch.maximum(dist, k_dist.unsqueeze(0)).masked_fill_(~neigh, 0.0)
    lrd = 1.0 / (reach.sum(1) / n_neigh + _LRD_EPS)
    return (neigh.to(torch.float64) @ lrd) / n_neigh / lrd


def retention_budget(length: int, ratio: float) -> int:
    """Number of frames a retention ratio allows: ``floor(ratio * length)``, at least 1 (0 when empty).

    Examples:
        >>> from continual.lof import retention_budget
        >>> retention_budget(10, 0.5), retention_budget(7, 0.5), retention_budget(3, 0.1), retention_budget(0, 0.5)
        (5, 3, 1, 0)
    """
    if not 0.0 < ratio <= 1.0:
        raise ValueError(f"retention ratio must be in (0, 1], got {ratio}")
    if length <= 0:
        return 0
    return min(length, max(1, math.floor(ratio * length + 1e-9)))


def select_keyframes(
    features: Tensor,
    k: int = DEFAULT_LOF_K,
    threshold: float = DEFAULT_LOF_THRESHOLD,
    max_ratio: float | None = None,
) -> Tensor:
    """Keyframes of one trajectory: the frames with ``LOF_k > threshold`` (the paper's set ``I``).

    With ``max_ratio`` the selection is capped at :func:`retention_budget` ``(L, max_ratio)`` frames, keeping
    the highest LOF (earliest first among equal scores); pass ``threshold=-math.inf`` to keep exactly that
    many (the fixed-ratio comparisons of the paper's ablations). Trajectories with ``L <= 2`` keep every
    frame, capped the same way.

    Args:
        features (Tensor): ``[L, D]`` floating-point features of one trajectory, in time order.
        k (int, optional): LOF neighbourhood size. Defaults to 20.
        threshold (float, optional): keep frames whose LOF is strictly greater. Defaults to 1.0.
        max_ratio (float, optional): retention cap in ``(0, 1]``. Defaults to ``None`` (no cap).

    Returns:
        Sorted ``[n]`` int64 tensor of frame indices (possibly empty).

    Examples:
        >>> import math
        >>> import torch
        >>> from continual.lof import select_keyframes
        >>> yaw = torch.tensor([0.0, 2, 4, 6, 8, 10, 90, 12, 14, 16]).deg2rad()  # frame 6 looks away
        >>> x = torch.stack([yaw.cos(), yaw.sin()], 1)
        >>> select_keyframes(x, k=3, threshold=2.0)
        tensor([6])
        >>> select_keyframes(x, k=3, max_ratio=0.1)
        tensor([6])
        >>> select_keyframes(x, k=3, threshold=-math.inf, max_ratio=0.3)
        tensor([6, 8, 9])
    """
    length = features.shape[0]
    if length <= 2:
        _check_features(features)
        keep = torch.arange(length, device=features.device)
        return keep if max_ratio is None else keep[: retention_budget(length, max_ratio)]
    scores = lof_scores(features, k)
    keep = torch.nonzero(scores > threshold).squeeze(1)
    if max_ratio is not None:
        budget = retention_budget(length, max_ratio)
        if keep.numel() > budget:
            order = torch.sort(scores[keep], descending=True, stable=True).indices
            keep = keep[order[:budget]].sort().values
    return keep

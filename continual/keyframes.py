"""Keyframe selection strategies for feature replay: ``full``, ``uniform``, ``lof`` (C-Nav) and ``cluster``.

Each strategy is a function ``select_*(features, ...) -> LongTensor`` of sorted frame indices of one
trajectory and a small selector class holding its configuration (keyword-only, ``state_dict`` /
``load_state_dict``), registered in :data:`SELECTORS` under the name the ablations use. The strategies
compared in the paper's Table "Ablation of adaptive experience selection" and retention-ratio figure:

* ``full``: every frame (no sampling).
* ``uniform``: evenly spaced frames, first and last included, a fixed retention ratio.
* ``lof``: frames with LOF > 1 in the frozen visual feature space (eq. 3-5), optionally capped at a
  retention ratio keeping the highest LOF (see :func:`continual.lof.select_keyframes`).
* ``cluster``: k-means with ``retention_budget(L, ratio)`` clusters on the L2-normalised features (the
  cosine geometry LOF uses), keeping the frame nearest to each centroid.

Depends on torch and :mod:`continual.lof` only.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any, ClassVar

import torch
from torch import Tensor

from .lof import (
    DEFAULT_KEYFRAME_RATIO,
    DEFAULT_LOF_K,
    DEFAULT_LOF_THRESHOLD,
    _check_features,
    retention_budget,
    select_keyframes,
)

__all__ = [
    "SELECTORS",
    "ClusterSelector",
    "FullSelector",
    "KeyframeSelector",
    "LOFSelector",
    "UniformSelector",
    "make_selector",
    "select_cluster",
    "select_full",
    "select_keyframes",
    "select_uniform",
]


def select_full(features: Tensor) -> Tensor:
    """All frames of the trajectory.

    Examples:
        >>> import torch
        >>> from continual.keyframes import select_full
        >>> select_full(torch.zeros(4, 0))
        tensor([0, 1, 2, 3])
    """
    return torch.arange(features.shape[0], device=features.device)


def select_uniform(features: Tensor, ratio: float = DEFAULT_KEYFRAME_RATIO) -> Tensor:
    """``retention_budget(L, ratio)`` evenly spaced frames, the first and the last included.

    Only the length of ``features`` is used, so ``[L, 0]`` features are fine.

    Examples:
        >>> import torch
        >>> from continual.keyframes import select_uniform
        >>> select_uniform(torch.zeros(10, 0), ratio=0.5)
        tensor([0, 2, 5, 7, 9])
    """
    length = features.shape[0]
    n = retention_budget(length, ratio)
    if n == length:
        return torch.arange(length, device=features.device)
    if n == 1:
        return torch.zeros(1, dtype=torch.long, device=features.device)
    positions = torch.arange(n, dtype=torch.float64, device=features.device) * ((length - 1) / (n - 1))
    return torch.floor(positions + 0.5).long()


def _kmeans_pp_init(x: Tensor, n: int, generator: torch.Generator) -> Tensor:
    length = x.shape[0]
    first = int(torch.randint(length, (1,), generator=generator))
    centers = [first]
    closest = ((x - x[first]) ** 2).sum(1)
    for _ in range(1, n):
        weights = closest.clone()
        weights[centers] = 0.0
        if float(weights.sum()) <= 0.0:
            weights = torch.ones(length, dtype=x.dtype)
            weights[centers] = 0.0
        nxt = int(torch.multinomial(weights, 1, generator=generator))
        centers.append(nxt)
        closest = torch.minimum(closest, ((x - x[nxt]) ** 2).sum(1))
    return x[centers].clone()


def select_cluster(
    features: Tensor, ratio: float = DEFAULT_KEYFRAME_RATIO, *, seed: int = 0, max_iter: int = 50
) -> Tensor:
    """Frames nearest to the centroids of a k-means clustering with ``retention_budget(L, ratio)`` clusters.

    k-means (k-means++ seeding from ``seed``, Lloyd iterations, an emptied cluster re-seeded at the frame
    farthest from its centroid among clusters with several members) runs on the L2-normalised features.
    Every cluster keeps at least one frame and contributes its member nearest to the centroid, so exactly
    ``retention_budget(L, ratio)`` distinct frames come back (repeated frames may fill several clusters).
    Deterministic for a given ``seed``.

    Examples:
        >>> import torch
        >>> from continual.keyframes import select_cluster
        >>> x = torch.tensor([[1.0, 0.0], [1.0, 0.1], [0.0, 1.0], [0.1, 1.0], [-1.0, 0.0], [-1.0, 0.1]])
        >>> select_cluster(x, ratio=0.5).shape
        torch.Size([3])
    """
    _check_features(features)
    length = features.shape[0]
    n = retention_budget(length, ratio)
    if n >= length:
        return torch.arange(length, device=features.device)
    x = torch.nn.functional.normalize(features.detach().to("cpu", torch.float64), dim=1)
    generator = torch.Generator().manual_seed(seed)
    centroids = _kmeans_pp_init(x, n, generator)
    assign = torch.full((length,), -1, dtype=torch.long)
    for _ in range(max_iter):
        dist = torch.cdist(x, centroids).pow_(2)
        new_assign = dist.argmin(1)
        counts = torch.bincount(new_assign, minlength=n)
        for empty in torch.nonzero(counts == 0).squeeze(1).tolist():
            own = dist.gather(1, new_assign.unsqueeze(1)).squeeze(1)
            own[counts[new_assign] <= 1] = -1.0
            far = int(own.argmax())
            counts[new_assign[far]] -= 1
            new_assign[far] = empty
            counts[empty] = 1
        if torch.equal(new_assign, assign):
            break
        assign = new_assign
        sums = torch.zeros_like(centroids).index_add_(0, assign, x)
        occupied = counts > 0
        centroids[occupied] = sums[occupied] / counts[occupied].unsqueeze(1).to(x.dtype)
    own = ((x - centroids[assign]) ** 2).sum(1)
    best = torch.full((n,), math.inf, dtype=x.dtype).scatter_reduce_(0, assign, own, "amin")
    is_best = own <= best[assign]
    frame = torch.full((n,), length, dtype=torch.long)
    frame.scatter_reduce_(0, assign[is_best], torch.nonzero(is_best).squeeze(1), "amin")
    return frame[frame < length].sort().values.to(features.device)


class KeyframeSelector(ABC):
    """Base class of the selection strategies: ``selector(features[L, D]) -> sorted LongTensor``.

    Subclasses set :attr:`name` (their key in :data:`SELECTORS`) and :attr:`needs_features` (``False`` when
    only the trajectory length matters), and implement :meth:`__call__` and :meth:`state_dict`, whose
    entries are exactly the keyword arguments of the constructor.
    """

    name: ClassVar[str]
    needs_features: ClassVar[bool] = True

    @abstractmethod
    def __call__(self, features: Tensor) -> Tensor: ...

    @abstractmethod
    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        unknown = set(state_dict) - set(self.state_dict())
        if unknown:
            raise KeyError(f"unknown {self.name} selector settings {sorted(unknown)}")
        for key, value in state_dict.items():
            setattr(self, key, value)

    def __repr__(self) -> str:
        args = ", ".join(f"{key}={value!r}" for key, value in self.state_dict().items())
        return f"{type(self).__name__}({args})"


class FullSelector(KeyframeSelector):
    """Keep every frame (the "Full" row of the ablation).

    Examples:
        >>> import torch
        >>> from continual.keyframes import FullSelector
        >>> FullSelector()(torch.zeros(3, 0))
        tensor([0, 1, 2])
    """

    name = "full"
    needs_features = False

    def __call__(self, features: Tensor) -> Tensor:
        return select_full(features)

    def state_dict(self) -> dict[str, Any]:
        return {}


class UniformSelector(KeyframeSelector):
    """Keep evenly spaced frames at a fixed retention ratio (the "Uniform" baseline).

    Keyword Args:
        ratio (float, optional): retention ratio in ``(0, 1]``. Defaults to 0.5.

    Examples:
        >>> import torch
        >>> from continual.keyframes import UniformSelector
        >>> UniformSelector(ratio=0.25)(torch.zeros(8, 0))
        tensor([0, 7])
    """

    name = "uniform"
    needs_features = False

    def __init__(self, *, ratio: float = DEFAULT_KEYFRAME_RATIO) -> None:
        retention_budget(1, ratio)
        self.ratio = ratio

    def __call__(self, features: Tensor) -> Tensor:
        return select_uniform(features, self.ratio)

    def state_dict(self) -> dict[str, Any]:
        return {"ratio": self.ratio}


class LOFSelector(KeyframeSelector):
    """Keep the frames with LOF above a threshold, at most half of each trajectory (C-Nav's adaptive
    experience selection with the paper's settings: ``k = 20``, LOF > 1, 50 % of each trajectory).

    Keyword Args:
        k (int, optional): LOF neighbourhood size. Defaults to 20.
        threshold (float, optional): keep frames with LOF strictly above it. Defaults to 1.0.
        max_ratio (float, optional): cap the selection at this retention ratio, highest LOF first.
            Defaults to 0.5 (the paper's keyframe ratio); ``None`` keeps every frame above the threshold.

    Examples:
        >>> import torch
        >>> from continual.keyframes import LOFSelector
        >>> yaw = torch.tensor([0.0, 2, 4, 6, 8, 10, 90, 12, 14, 16]).deg2rad()  # frame 6 looks away
        >>> LOFSelector(k=3, max_ratio=0.1)(torch.stack([yaw.cos(), yaw.sin()], 1))
        tensor([6])
    """

    name = "lof"

    def __init__(
        self,
        *,
        k: int = DEFAULT_LOF_K,
        threshold: float = DEFAULT_LOF_THRESHOLD,
        max_ratio: float | None = DEFAULT_KEYFRAME_RATIO,
    ) -> None:
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        if max_ratio is not None:
            retention_budget(1, max_ratio)
        self.k = k
        self.threshold = threshold
        self.max_ratio = max_ratio

    def __call__(self, features: Tensor) -> Tensor:
        return select_keyframes(features, self.k, self.threshold, self.max_ratio)

    def state_dict(self) -> dict[str, Any]:
        return {"k": self.k, "threshold": self.threshold, "max_ratio": self.max_ratio}


class ClusterSelector(KeyframeSelector):
    """Keep the frame nearest to each k-means centroid (the "clustering" baseline of the ratio ablation).

    Keyword Args:
        ratio (float, optional): clusters per frame, in ``(0, 1]``. Defaults to 0.5.
        seed (int, optional): seed of the k-means++ initialisation. Defaults to 0.
        max_iter (int, optional): maximum Lloyd iterations. Defaults to 50.

    Examples:
        >>> import torch
        >>> from continual.keyframes import ClusterSelector
        >>> ClusterSelector(ratio=0.5, seed=1)(torch.randn(10, 4)).numel()
        5
    """

    name = "cluster"

    def __init__(self, *, ratio: float = DEFAULT_KEYFRAME_RATIO, seed: int = 0, max_iter: int = 50) -> None:
        retention_budget(1, ratio)
        self.ratio = ratio
        self.seed = seed
        self.max_iter = max_iter

    def __call__(self, features: Tensor) -> Tensor:
        return select_cluster(features, self.ratio, seed=self.seed, max_iter=self.max_iter)

    def state_dict(self) -> dict[str, Any]:
        return {"ratio": self.ratio, "seed": self.seed, "max_iter": self.max_iter}


SELECTORS: dict[str, type[KeyframeSelector]] = {
    cls.name: cls for cls in (FullSelector, UniformSelector, LOFSelector, ClusterSelector)
}


def make_selector(name: str, **kwargs: Any) -> KeyframeSelector:
    """Build the selector registered as ``name`` with its keyword arguments.

    Examples:
        >>> from continual.keyframes import make_selector
        >>> make_selector("lof")  # the paper's settings
        LOFSelector(k=20, threshold=1.0, max_ratio=0.5)
        >>> make_selector("lof", max_ratio=None)  # every frame with LOF > 1
        LOFSelector(k=20, threshold=1.0, max_ratio=None)
        >>> make_selector("x")
        Traceback (most recent call last):
        ...
        ValueError: unknown sampling 'x' (expected one of: full, uniform, lof, cluster)
    """
    if name not in SELECTORS:
        raise ValueError(f"unknown sampling {name!r} (expected one of: {', '.join(SELECTORS)})")
    return SELECTORS[name](**kwargs)

"""A torchrl feature-replay buffer with keyframe selection and class-balanced sampling (C-Nav's buffer B).

Three torchrl components and the buffer that wires them together:

* :class:`KeyframeWriter`: a ``TensorDictRoundRobinWriter`` that, given whole trajectories, writes only
  the frames a :mod:`continual.keyframes` selector keeps (LOF by default), chosen on the
  ``selection_features`` entry (frozen visual features, dropped before storing).
* :class:`ClassBalancedSampler`: draws a category uniformly, then a frame (or a trajectory, then a frame)
  uniformly within it; also draws whole stored keyframe sub-trajectories for sequence decoders.
* :class:`FeatureBuffer`: a ``TensorDictReplayBuffer`` on a ``LazyMemmapStorage`` with the two above, the
  entry schema below, :meth:`FeatureBuffer.sample_sequences` (padded ``[B, T]`` batches with a ``mask``),
  :meth:`FeatureBuffer.nbytes` and an atomic :meth:`FeatureBuffer.dumps`.

Entry schema (one entry per kept frame; ``L`` frames per trajectory passed to ``extend``):

==================== ========= ====================================================================
key                  per frame meaning
==================== ========= ====================================================================
features             float [D] the encoder output ``f_k(o_t)`` replayed to the decoder
action               long      expert action ``a_t``
prev_action          long      ``a_{t-1}`` in the full trajectory (for the inflection weight)
category             long      goal category id (the unit of class balance)
stage                long      continual stage that stored the trajectory
traj_id              long      trajectory id, unique across the buffer
t                    long      step of the frame in its full trajectory
index                long      storage slot (written by torchrl)
selection_features   float [V] input only: features the selector sees (frozen CLIP in the paper)
==================== ========= ====================================================================

Other keys are stored as given (the same keys for every trajectory). Depends on torch, tensordict, torchrl
and :mod:`continual.keyframes` only, so the module can be copied into any torchrl project.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import Sampler, Storage, TensorDictRoundRobinWriter

from .keyframes import KeyframeSelector, make_selector

__all__ = ["ENTRY_KEYS", "ClassBalancedSampler", "FeatureBuffer", "KeyframeWriter"]

ENTRY_KEYS: tuple[str, ...] = ("features", "action", "prev_action", "category", "stage", "traj_id", "t")
WITHIN: tuple[str, ...] = ("frame", "trajectory")


def _selector_state(selector: KeyframeSelector) -> dict[str, Any]:
    return {"name": selector.name, **selector.state_dict()}


def _selector_from_state(state: dict[str, Any]) -> KeyframeSelector:
    state = dict(state)
    return make_selector(state.pop("name"), **state)


class KeyframeWriter(TensorDictRoundRobinWriter):
    """Round-robin writer that stores only the keyframes of each trajectory it is given.

    ``extend(data)`` takes a 1-D TensorDict of one or more whole trajectories (rows grouped by
    ``traj_key``, ordered by ``step_key`` within each; without ``traj_key`` the batch is one trajectory),
    runs the selector on ``data[selection_key]`` of each trajectory, and writes the kept rows without
    ``selection_key``. It returns, for every input row, the storage slot it went to, or ``-1`` for a row
    the selector dropped (so ``TensorDictReplayBuffer.extend`` works unchanged). ``add`` writes its single
    frame as is. Counters ``trajectories_seen``, ``frames_seen`` and ``frames_kept`` measure retention; they
    and the selector settings travel with ``state_dict`` and ``dumps``. They are process-local.

    Keyword Args:
        selector (str or KeyframeSelector, optional): a name in :data:`continual.keyframes.SELECTORS` (with
            default settings) or a selector. Defaults to ``"lof"``.
        selection_key (str, optional): entry the selector reads. Defaults to ``"selection_features"``;
            may be absent for selectors that only need the length (``full``, ``uniform``).
        traj_key (str, optional): trajectory id entry. Defaults to ``"traj_id"``.
        step_key (str, optional): time-step entry. Defaults to ``"t"``.
        keep_selection_features (bool, optional): store ``selection_key`` too. Defaults to ``False``.
        compilable (bool, optional): see ``RoundRobinWriter``. Defaults to ``False``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from continual.feature_buffer import KeyframeWriter
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), writer=KeyframeWriter(selector="uniform"))
        >>> traj = TensorDict(obs=torch.randn(10, 3), traj_id=torch.zeros(10, dtype=torch.long), batch_size=[10])
        >>> rb.extend(traj)
        tensor([ 0, -1,  1, -1, -1,  2, -1,  3, -1,  4])
        >>> len(rb), rb.writer.frames_kept, rb.writer.frames_seen
        (5, 5, 10)
    """

    def __init__(
        self,
        *,
        selector: str | KeyframeSelector = "lof",
        selection_key: str = "selection_features",
        traj_key: str = "traj_id",
        step_key: str = "t",
        keep_selection_features: bool = False,
        compilable: bool = False,
    ) -> None:
        super().__init__(compilable=compilable)
        self.selector = make_selector(selector) if isinstance(selector, str) else selector
        self.selection_key = selection_key
        self.traj_key = traj_key
        self.step_key = step_key
        self.keep_selection_features = keep_selection_features
        self.trajectories_seen = 0
        self.frames_seen = 0
        self.frames_kept = 0

    def _kept_rows(self, data: TensorDictBase) -> tuple[Tensor, int]:
        length = data.shape[0]
        rows = torch.arange(length, device=data.device)
        traj = data.get(self.traj_key, None)
        if traj is None:
            groups = [rows]
        else:
            _, inverse = torch.unique(traj.reshape(length), return_inverse=True)
            groups = [rows[inverse == code] for code in range(int(inverse.max()) + 1)]
        step = data.get(self.step_key, None)
        features = data.get(self.selection_key, None)
        if features is None and self.selector.needs_features:
            raise KeyError(
                f"the {self.selector.name!r} selector reads {self.selection_key!r}, which the data lacks "
                f"(keys: {sorted(map(str, data.keys()))})"
            )
        kept = []
        for group in groups:
            if step is not None:
                group = group[torch.sort(step.reshape(length)[group], stable=True).indices]
            feats = features[group] if features is not None else torch.empty(group.numel(), 0)
            kept.append(group[self.selector(feats).to(group.device)])
        return torch.cat(kept), len(groups)

    def add(self, data: Any) -> int | Tensor:
        if not self.keep_selection_features and self.selection_key in data.keys():
            data = data.exclude(self.selection_key)
        self.frames_seen += 1
        self.frames_kept += 1
        return super().add(data)

    def extend(self, data: TensorDictBase) -> Tensor:
        if data.batch_dims != 1:
            raise ValueError(f"expected a 1-D TensorDict of trajectory frames, got batch_size {tuple(data.shape)}")
        if data.shape[0] == 0:
            return torch.empty(0, dtype=torch.long, device=data.device)
        kept, n_traj = self._kept_rows(data)
        index = torch.full((data.shape[0],), -1, dtype=torch.long, device=data.device)
        self.trajectories_seen += n_traj
        self.frames_seen += data.shape[0]
        self.frames_kept += kept.numel()
        if kept.numel():
            selected = data[kept]
            if not self.keep_selection_features:
                selected = selected.exclude(self.selection_key)
            index[kept] = super().extend(selected).to(index.device)
        return index

    def _extra_state(self) -> dict[str, Any]:
        return {
            "selector": _selector_state(self.selector),
            "trajectories_seen": self.trajectories_seen,
            "frames_seen": self.frames_seen,
            "frames_kept": self.frames_kept,
        }

    def _load_extra_state(self, state: dict[str, Any]) -> None:
        self.selector = _selector_from_state(state["selector"])
        self.trajectories_seen = state["trajectories_seen"]
        self.frames_seen = state["frames_seen"]
        self.frames_kept = state["frames_kept"]

    def state_dict(self) -> dict[str, Any]:
        return {**super().state_dict(), **self._extra_state()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        super().load_state_dict(state_dict)
        self._load_extra_state(state_dict)

    def dumps(self, path: str | Path) -> None:
        super().dumps(path)
        with open(Path(path).absolute() / "keyframe_writer.json", "w") as file:
            json.dump(self._extra_state(), file)

    def loads(self, path: str | Path) -> None:
        super().loads(path)
        with open(Path(path).absolute() / "keyframe_writer.json") as file:
            self._load_extra_state(json.load(file))

    def _empty(self, empty_write_count: bool = True) -> None:
        super()._empty(empty_write_count)
        self.trajectories_seen = self.frames_seen = self.frames_kept = 0

    def __repr__(self) -> str:
        return f"{type(self).__name__}(selector={self.selector!r}, kept={self.frames_kept}/{self.frames_seen})"


class _Index:
    """Row groupings of the storage by category and by trajectory, rebuilt after every write."""

    def __init__(self, category: Tensor, traj: Tensor, step: Tensor) -> None:
        self.size = category.numel()
        self.categories, cat_code = torch.unique(category, return_inverse=True)
        n_cat = self.categories.numel()
        self.frame_order = torch.argsort(cat_code, stable=True)
        self.cat_frames = torch.bincount(cat_code, minlength=n_cat)
        self.cat_frame_start = self.cat_frames.cumsum(0) - self.cat_frames
        _, traj_code = torch.unique(traj, return_inverse=True)
        by_step = torch.argsort(step, stable=True)
        self.traj_order = by_step[torch.argsort(traj_code[by_step], stable=True)]
        self.traj_len = torch.bincount(traj_code)
        self.traj_start = self.traj_len.cumsum(0) - self.traj_len
        traj_cat = cat_code[self.traj_order[self.traj_start]]
        if not torch.equal(cat_code[self.traj_order], traj_cat.repeat_interleave(self.traj_len)):
            raise ValueError("a trajectory id is stored with more than one category")
        self.cat_traj_order = torch.argsort(traj_cat, stable=True)
        self.cat_trajs = torch.bincount(traj_cat, minlength=n_cat)
        self.cat_traj_start = self.cat_trajs.cumsum(0) - self.cat_trajs


class ClassBalancedSampler(Sampler):
    """Samples a goal category uniformly, then uniformly within it.

    With ``within="frame"`` a frame is drawn uniformly among the category's stored frames; with
    ``within="trajectory"`` a trajectory is drawn uniformly among the category's trajectories, then a frame
    within it (long trajectories are then not favoured). :meth:`sample_trajectories` draws whole stored
    sub-trajectories the same way, for sequence decoders. Categories are those present in the storage;
    the row groupings are read from the storage (``storage[:]``, a memory-map view) after each write.
    The random draws use the replay buffer's generator.

    Keyword Args:
        within (str, optional): ``"frame"`` or ``"trajectory"``. Defaults to ``"frame"``.
        category_key (str, optional): category entry. Defaults to ``"category"``.
        traj_key (str, optional): trajectory id entry. Defaults to ``"traj_id"``.
        step_key (str, optional): time-step entry, orders frames in :meth:`sample_trajectories`.
            Defaults to ``"t"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from continual.feature_buffer import ClassBalancedSampler
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), sampler=ClassBalancedSampler())
        >>> category = torch.tensor([0] * 9 + [1])  # category 1 has one frame out of ten
        >>> _ = rb.extend(TensorDict(category=category, traj_id=category, t=torch.arange(10), batch_size=[10]))
        >>> rb.set_rng(torch.Generator().manual_seed(0))
        >>> (rb.sample(2000)["category"] == 1).float().mean().round(decimals=1).item()
        0.5
    """

    requires_shared_state = False

    def __init__(
        self,
        *,
        within: Literal["frame", "trajectory"] = "frame",
        category_key: str = "category",
        traj_key: str = "traj_id",
        step_key: str = "t",
    ) -> None:
        if within not in WITHIN:
            raise ValueError(f"unknown within {within!r} (expected one of: {', '.join(WITHIN)})")
        self.within = within
        self.category_key = category_key
        self.traj_key = traj_key
        self.step_key = step_key
        self._index: _Index | None = None

    def _get_index(self, storage: Storage) -> _Index:
        size = len(storage)
        if size == 0:
            raise RuntimeError("cannot sample from an empty storage")
        if self._index is None or self._index.size != size:
            data = storage[:]
            step = data.get(self.step_key, None)
            self._index = _Index(
                data.get(self.category_key).reshape(size).to("cpu", torch.long),
                data.get(self.traj_key).reshape(size).to("cpu", torch.long),
                torch.arange(size) if step is None else step.reshape(size).to("cpu", torch.long),
            )
        return self._index

    def _uniform_below(self, counts: Tensor) -> Tensor:
        draw = torch.rand(counts.shape, generator=self._rng, dtype=torch.float64)
        return torch.minimum((draw * counts).long(), counts - 1)

    def _draw_trajectories(self, index: _Index, batch_size: int) -> Tensor:
        cat = torch.randint(index.categories.numel(), (batch_size,), generator=self._rng)
        pos = index.cat_traj_start[cat] + self._uniform_below(index.cat_trajs[cat])
        return index.cat_traj_order[pos]

    def sample(self, storage: Storage, batch_size: int) -> tuple[Tensor, dict]:
        index = self._get_index(storage)
        if self.within == "frame":
            cat = torch.randint(index.categories.numel(), (batch_size,), generator=self._rng)
            pos = index.cat_frame_start[cat] + self._uniform_below(index.cat_frames[cat])
            return index.frame_order[pos], {}
        traj = self._draw_trajectories(index, batch_size)
        pos = index.traj_start[traj] + self._uniform_below(index.traj_len[traj])
        return index.traj_order[pos], {}

    def sample_trajectories(
        self, storage: Storage, batch_size: int, max_len: int | None = None
    ) -> tuple[Tensor, Tensor]:
        """Storage slots of ``batch_size`` stored trajectories, ordered by step, padded with ``-1``.

        A category is drawn uniformly, then one of its trajectories; a trajectory longer than ``max_len``
        contributes a uniformly placed window of ``max_len`` consecutive stored frames.

        Returns:
            ``(index, mask)``, both ``[batch_size, T]`` with ``T`` the longest drawn length (at most
            ``max_len``); ``mask`` is ``True`` on real frames.
        """
        if max_len is not None and max_len < 1:
            raise ValueError(f"max_len must be >= 1, got {max_len}")
        index = self._get_index(storage)
        traj = self._draw_trajectories(index, batch_size)
        length = index.traj_len[traj]
        start = index.traj_start[traj]
        if max_len is not None:
            window = length.clamp(max=max_len)
            start = start + self._uniform_below(length - window + 1)
            length = window
        steps = torch.arange(int(length.max()))
        mask = steps < length.unsqueeze(1)
        pos = torch.where(mask, start.unsqueeze(1) + steps, 0)
        return index.traj_order[pos].masked_fill(~mask, -1), mask

    def categories(self, storage: Storage) -> Tensor:
        """Sorted category ids present in the storage."""
        return self._get_index(storage).categories.clone() if len(storage) else torch.empty(0, dtype=torch.long)

    def num_trajectories(self, storage: Storage) -> int:
        """Number of distinct trajectory ids in the storage."""
        return self._get_index(storage).traj_len.numel() if len(storage) else 0

    def extend(self, index: Tensor) -> None:
        self._index = None

    def add(self, index: int) -> None:
        self._index = None

    def mark_update(self, index: int | Tensor, *, storage: Storage | None = None) -> None:
        self._index = None

    def _empty(self) -> None:
        self._index = None

    def state_dict(self) -> dict[str, Any]:
        return {
            "within": self.within,
            "category_key": self.category_key,
            "traj_key": self.traj_key,
            "step_key": self.step_key,
        }

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if state_dict["within"] not in WITHIN:
            raise ValueError(f"unknown within {state_dict['within']!r} (expected one of: {', '.join(WITHIN)})")
        self.within = state_dict["within"]
        self.category_key = state_dict["category_key"]
        self.traj_key = state_dict["traj_key"]
        self.step_key = state_dict["step_key"]
        self._index = None

    def dumps(self, path: str | Path) -> None:
        path = Path(path).absolute()
        path.mkdir(exist_ok=True)
        with open(path / "class_balanced_sampler.json", "w") as file:
            json.dump(self.state_dict(), file)

    def loads(self, path: str | Path) -> None:
        with open(Path(path).absolute() / "class_balanced_sampler.json") as file:
            self.load_state_dict(json.load(file))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(within={self.within!r})"


class FeatureBuffer(TensorDictReplayBuffer):
    """C-Nav's feature buffer: keyframe features of past trajectories, replayed class-balanced.

    ``extend`` takes whole trajectories with the entries of :data:`ENTRY_KEYS` (integer entries are cast
    to ``long``) plus ``selection_features`` for feature-based selectors, and keeps the frames the selector
    picks. ``sample`` draws single frames class-balanced, :meth:`sample_sequences` draws padded ordered
    sub-trajectories. ``dumps``/``loads`` round-trip storage, writer, sampler and generator state; load into
    a buffer built with the same ``max_size``.

    Keyword Args:
        max_size (int): capacity in frames; when full the oldest frames are overwritten.
        scratch_dir (str or Path, optional): directory of the memory-mapped storage. Defaults to a
            temporary directory removed at exit.
        selector (str or KeyframeSelector, optional): keyframe selector. Defaults to ``"lof"`` (LOF > 1,
            ``k = 20``, at most 50 % of each trajectory: the paper's settings).
        within (str, optional): ``"frame"`` or ``"trajectory"``, see :class:`ClassBalancedSampler`.
            Defaults to ``"frame"``.
        selection_key (str, optional): entry the selector reads. Defaults to ``"selection_features"``.
        keep_selection_features (bool, optional): store it too. Defaults to ``False``.
        batch_size (int, optional): default batch size of ``sample`` and :meth:`sample_sequences`.
        generator (torch.Generator, optional): random generator of the sampler (saved by ``dumps``).
        transform (Transform, optional): applied to sampled batches, as in ``TensorDictReplayBuffer``.

    Examples:
        >>> import torch
        >>> from continual.feature_buffer import FeatureBuffer
        >>> buffer = FeatureBuffer(max_size=1000, selector="uniform", generator=torch.Generator().manual_seed(0))
        >>> for traj_id in range(4):
        ...     traj = FeatureBuffer.trajectory(
        ...         features=torch.randn(20, 8), action=torch.randint(6, (20,)), category=traj_id % 2,
        ...         stage=0, traj_id=traj_id, no_prev_action=6)
        ...     _ = buffer.extend(traj)
        >>> len(buffer), buffer.nbytes()
        (40, 3520)
        >>> batch = buffer.sample_sequences(3, max_len=6)
        >>> batch.batch_size, batch["mask"].all().item(), bool((batch["t"].diff(dim=1) > 0).all())
        (torch.Size([3, 6]), True, True)
    """

    def __init__(
        self,
        *,
        max_size: int,
        scratch_dir: str | Path | None = None,
        selector: str | KeyframeSelector = "lof",
        within: Literal["frame", "trajectory"] = "frame",
        selection_key: str = "selection_features",
        keep_selection_features: bool = False,
        batch_size: int | None = None,
        generator: torch.Generator | None = None,
        transform: Any = None,
    ) -> None:
        super().__init__(
            storage=LazyMemmapStorage(max_size, scratch_dir=scratch_dir),
            sampler=ClassBalancedSampler(within=within),
            writer=KeyframeWriter(
                selector=selector, selection_key=selection_key, keep_selection_features=keep_selection_features
            ),
            batch_size=batch_size,
            generator=generator,
            transform=transform,
        )

    @staticmethod
    def trajectory(
        *,
        features: Tensor,
        action: Tensor,
        category: int,
        stage: int,
        traj_id: int,
        selection_features: Tensor | None = None,
        prev_action: Tensor | None = None,
        no_prev_action: int | None = None,
        **extra: Tensor,
    ) -> TensorDictBase:
        """One trajectory as a TensorDict in the entry schema, ``t = 0 .. L-1``.

        ``prev_action`` defaults to ``action`` shifted by one step with ``no_prev_action`` at ``t = 0``
        (pass one of the two).
        """
        length = features.shape[0]
        if prev_action is None:
            if no_prev_action is None:
                raise ValueError("pass prev_action or no_prev_action (the id used at t = 0)")
            prev_action = torch.cat([action.new_full((1,), no_prev_action), action[:-1]])[:length]
        entries = {
            "features": features,
            "action": action.long(),
            "prev_action": prev_action.long(),
            "category": torch.full((length,), category, dtype=torch.long),
            "stage": torch.full((length,), stage, dtype=torch.long),
            "traj_id": torch.full((length,), traj_id, dtype=torch.long),
            "t": torch.arange(length),
            **extra,
        }
        if selection_features is not None:
            entries["selection_features"] = selection_features
        return TensorDict(entries, batch_size=[length])

    def _check_entries(self, data: TensorDictBase) -> TensorDictBase:
        missing = [key for key in ENTRY_KEYS if key not in data.keys()]
        if missing:
            raise KeyError(f"trajectory lacks {missing} (a FeatureBuffer entry needs: {', '.join(ENTRY_KEYS)})")
        if data.batch_dims != 1:
            raise ValueError(f"expected a 1-D TensorDict of trajectory frames, got batch_size {tuple(data.shape)}")
        features = data.get("features")
        if not features.is_floating_point() or features.ndim != 2:
            raise TypeError(f"'features' must be floating point [L, D], got {features.dtype} {tuple(features.shape)}")
        data = data.copy()
        for key in ENTRY_KEYS[1:]:
            value = data.get(key)
            if value.is_floating_point() or value.is_complex() or value.ndim != 1:
                raise TypeError(f"{key!r} must be an integer [L] tensor, got {value.dtype} {tuple(value.shape)}")
            data.set(key, value.long())
        return data

    def extend(self, tensordicts: TensorDictBase, *, update_priority: bool | None = None) -> Tensor:
        """Add whole trajectories; returns each input frame's storage slot, ``-1`` where not kept."""
        return super().extend(self._check_entries(tensordicts), update_priority=update_priority)

    def sample_sequences(self, batch_size: int | None = None, max_len: int | None = None) -> TensorDictBase:
        """A ``[B, T]`` batch of stored keyframe sub-trajectories, ordered by ``t``, zero-padded.

        Categories are drawn uniformly, then trajectories within them; a trajectory longer than ``max_len``
        contributes a random window of ``max_len`` consecutive keyframes. ``T`` is the longest drawn
        length. ``mask`` (bool ``[B, T]``) marks real frames; ``index`` is the storage slot (``-1`` on
        padding).
        """
        batch_size = self.batch_size if batch_size is None else batch_size
        if batch_size is None:
            raise ValueError("pass batch_size (the buffer has no default)")
        index, mask = self.sampler.sample_trajectories(self.storage, batch_size, max_len)
        data = self.storage[index.clamp(min=0).reshape(-1)].reshape(index.shape)
        data = data.apply(lambda x: x.masked_fill(~mask.reshape(mask.shape + (1,) * (x.ndim - 2)), 0))
        data.set("index", index)
        data.set("mask", mask)
        if len(self.transform):
            data = self.transform(data)
        return data

    def nbytes(self) -> int:
        """Bytes held by the stored entries (all keys, filled slots only)."""
        return int(self.storage[:].bytes()) if len(self) else 0

    def categories(self) -> Tensor:
        """Sorted category ids present in the buffer."""
        return self.sampler.categories(self.storage)

    def num_trajectories(self) -> int:
        """Number of distinct trajectories with at least one stored frame."""
        return self.sampler.num_trajectories(self.storage)

    def dumps(self, path: str | Path) -> None:
        """Save the buffer to the directory ``path``, replacing it only once the new copy is complete.

        When the storage's ``scratch_dir`` lies inside ``path`` (torchrl's zero-copy checkpoint layout) the
        dump is written in place instead. A buffer that never stored a frame cannot be dumped.
        """
        if not self.storage.initialized:
            raise RuntimeError("cannot dump an empty FeatureBuffer: torchrl creates its storage at the first write")
        path = Path(path).absolute()
        scratch = self.storage.scratch_dir
        if scratch is not None and Path(scratch).absolute().is_relative_to(path):
            super().dumps(path)
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
        try:
            super().dumps(staging)
            # the swap of cnav_sapien.fileio.replace_directory, repeated so the buffer imports no cnav_sapien
            if path.exists():
                previous = Path(tempfile.mkdtemp(prefix=f".{path.name}.old.", dir=path.parent))
                path.rename(previous / path.name)
                staging.rename(path)
                shutil.rmtree(previous)
            else:
                staging.rename(path)
        finally:
            shutil.rmtree(staging, ignore_errors=True)

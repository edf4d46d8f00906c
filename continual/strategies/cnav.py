"""C-Nav: dual-path anti-forgetting (feature distillation + feature replay) with adaptive experience selection.

Loss of stage k >= 1 (paper eq. 1, 2, 6): L = L_curr + lambda_KD * L_KD + lambda_FR * L_FR, with

* L_KD: distance between the frozen previous-stage encoder's features f_{k-1}(o_t) and the current
  f_k(o_t) on the current batch, per step (squared l2 as eq. 1, or l2: the paper's appendix uses l2 on
  HM3D and squared l2 on MP3D, `KD_DISTANCE_BY_SPLIT`), averaged over the batch's valid steps;
* L_FR: the inflection-weighted BC loss (`agents.bc.bc_loss`) of the current decoder on stored keyframe
  features h_t drawn class-balanced from the feature buffer (`FeatureBuffer.sample_sequences`), decoded as
  `policy.decode(h, {"mask", "objectgoal", "action", "prev_action"})`.

After each stage: p trajectories per category of the stage are drawn, keyframes are selected on the frozen
visual features (`rgb_feat`, the frozen backbone's output) by LOF > 1 (capped at `retention`, 50 % by
default as in App. B), and f_k(o_t) of the kept frames goes into the buffer (Algorithm 1, lines 17-24).

Ablations (options here; names in `continual.strategies.ABLATIONS`): `kd=False` (no_kd), `fr=False`
(no_fr: no buffer at all), `sampling` full / uniform / lof / cluster, `retention` (the budget cap),
`frozen_encoder` (encoder frozen from stage 1 on, which makes KD pointless, so it is off).
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import torch
from tensordict import TensorDict, TensorDictBase

from agents.bc import bc_loss
from agents.hyperparams import PAPER
from agents.policy import NavPolicy
from continual.feature_buffer import FeatureBuffer
from continual.keyframes import SELECTORS, KeyframeSelector, make_selector

from .base import (
    StageData,
    Strategy,
    StrategyError,
    follow_device,
    frozen_copy,
    masked_mean,
    module_bytes,
    sample_per_category,
    trajectory_category,
)

KD_DISTANCES: tuple[str, ...] = ("squared_l2", "l2")
KD_DISTANCE_BY_SPLIT: dict[str, str] = {"hm3d": "l2", "mp3d": "squared_l2"}
SAMPLINGS: tuple[str, ...] = tuple(SELECTORS)
REPLAY_KEYS: tuple[str, ...] = ("mask", "objectgoal", "action", "prev_action")


def kd_distance_for_split(split: str) -> str:
    """The paper's L_KD distance for a benchmark split (App. A): l2 on hm3d, squared l2 on mp3d."""
    if split not in KD_DISTANCE_BY_SPLIT:
        raise StrategyError(f"unknown split {split!r} (expected one of: {', '.join(KD_DISTANCE_BY_SPLIT)})")
    return KD_DISTANCE_BY_SPLIT[split]


def feature_distillation_loss(features: torch.Tensor, teacher_features: torch.Tensor, mask: torch.Tensor,
                              distance: str = "squared_l2") -> torch.Tensor:
    """Mean over the valid steps of ||f_{k-1}(o_t) - f_k(o_t)|| (`"l2"`) or its square (`"squared_l2"`).

    The l2 norm is taken as sqrt of the squared norm where it is positive and 0 elsewhere, so the loss is
    exactly 0 with a zero (not NaN) gradient at the start of a stage, where both encoders agree.
    """
    if distance not in KD_DISTANCES:
        raise StrategyError(f"unknown kd distance {distance!r} (expected one of: {', '.join(KD_DISTANCES)})")
    squared = (features.float() - teacher_features.float()).pow(2).sum(-1)
    if distance == "l2":
        positive = squared > 0
        squared = torch.where(positive, squared.clamp_min(1e-30).sqrt(), squared)
    return masked_mean(squared, mask)


def feature_replay_loss(policy: NavPolicy, replay: Mapping[str, torch.Tensor],
                        gamma: float = PAPER.inflection_gamma) -> torch.Tensor:
    """L_FR (eq. 2): `bc_loss` of the policy's decoder on stored features.

    `replay` is a `[B, T]` batch of the feature buffer (`features`, `action`, `prev_action`, `category`,
    `mask`), e.g. `FeatureBuffer.sample_sequences`; the category is the decoder's `objectgoal`.
    """
    inputs = {"mask": replay["mask"], "objectgoal": replay["category"], "action": replay["action"],
              "prev_action": replay["prev_action"]}
    logits = policy.decode(replay["features"], inputs)
    return bc_loss(logits, replay["action"], replay["mask"], gamma)


class CNavStrategy(Strategy):
    """C-Nav (paper Sec. 4, Algorithm 1); see the module docstring for the losses and the buffer.

    Keyword Args:
        lambda_kd (float): weight of L_KD. Defaults to `PAPER.lambda_kd` (5).
        lambda_fr (float): weight of L_FR. Defaults to `PAPER.lambda_fr` (5).
        kd (bool): use feature distillation. Defaults to True (ablation `no_kd`: False).
        fr (bool): use feature replay and keep a buffer. Defaults to True (ablation `no_fr`: False).
        kd_distance (str): "squared_l2" (eq. 1) or "l2"; see `kd_distance_for_split`.
        sampling (str): keyframe selector, one of full, uniform, lof, cluster. Defaults to "lof".
        retention (float or None): the keyframe budget per trajectory: the cap of lof (None: every frame
            with LOF > 1), the ratio of uniform and cluster. Defaults to `PAPER.keyframe_ratio` (0.5).
        frozen_encoder (bool): freeze the encoder from stage 1 on (then no KD). Defaults to False.
        per_category (int): p, trajectories per category whose keyframes are stored. Defaults to
            `PAPER.replay_per_category` (80).
        replay_batch_size (int or None): trajectories per L_FR batch. Defaults to None (the current
            batch's size).
        replay_max_len (int or None): longest replayed keyframe window. Defaults to None (the decoder's
            `max_len` where it has one).
        lof_k (int): LOF neighbourhood. Defaults to `PAPER.lof_k` (20).
        lof_threshold (float): keep frames with LOF above it. Defaults to `PAPER.lof_threshold` (1).
        scratch_dir (str or None): folder for the buffer's memory maps. Defaults to None (a temporary one).
        seed (int): seeds the trajectory draw, the clustering and the buffer's sampler.
    """

    name: ClassVar[str] = "cnav"
    memory_kind: ClassVar[str | None] = "buffer"

    def __init__(self, *, lambda_kd: float = PAPER.lambda_kd, lambda_fr: float = PAPER.lambda_fr, kd: bool = True,
                 fr: bool = True, kd_distance: str = "squared_l2", sampling: str = "lof",
                 retention: float | None = PAPER.keyframe_ratio, frozen_encoder: bool = False,
                 per_category: int = PAPER.replay_per_category, replay_batch_size: int | None = None,
                 replay_max_len: int | None = None, lof_k: int = PAPER.lof_k,
                 lof_threshold: float = PAPER.lof_threshold, scratch_dir: str | None = None, seed: int = 0) -> None:
        super().__init__(seed=seed)
        if kd_distance not in KD_DISTANCES:
            raise StrategyError(f"unknown kd distance {kd_distance!r} (expected one of: {', '.join(KD_DISTANCES)})")
        if per_category < 1:
            raise StrategyError(f"cnav per_category must be >= 1, got {per_category}")
        self.lambda_kd = lambda_kd
        self.lambda_fr = lambda_fr
        self.kd = kd
        self.fr = fr
        self.kd_distance = kd_distance
        self.sampling = sampling
        self.retention = retention
        self.frozen_encoder = frozen_encoder
        self.per_category = per_category
        self.replay_batch_size = replay_batch_size
        self.replay_max_len = replay_max_len
        self.lof_k = lof_k
        self.lof_threshold = lof_threshold
        self.scratch_dir = scratch_dir
        self.selector = self._make_selector()
        self.teacher: torch.nn.Module | None = None
        self.buffer: FeatureBuffer | None = None
        self.buffer_generator = torch.Generator().manual_seed(seed + 1)
        self._next_traj_id = 0
        self._buffer_dir: Path | None = None
        self._encoder_requires_grad: dict[str, bool] = {}

    def _make_selector(self) -> KeyframeSelector:
        if self.sampling not in SELECTORS:
            raise StrategyError(f"unknown sampling {self.sampling!r} (expected one of: {', '.join(SAMPLINGS)})")
        if self.retention is None and self.sampling in ("uniform", "cluster"):
            raise StrategyError(f"sampling {self.sampling!r} needs a retention ratio in (0, 1], got None")
        try:
            if self.sampling == "lof":
                return make_selector("lof", k=self.lof_k, threshold=self.lof_threshold, max_ratio=self.retention)
            if self.sampling == "uniform":
                return make_selector("uniform", ratio=self.retention)
            if self.sampling == "cluster":
                return make_selector("cluster", ratio=self.retention, seed=self.seed)
        except ValueError as e:
            raise StrategyError(f"bad cnav sampling settings: {e}") from None
        return make_selector("full")

    @property
    def uses_kd(self) -> bool:
        """Whether L_KD is on (`kd`, and the encoder is not frozen)."""
        return self.kd and not self.frozen_encoder and self.lambda_kd != 0

    @property
    def ablations(self) -> tuple[str, ...]:
        """The ablation names this configuration corresponds to (empty for the paper's C-Nav)."""
        names = []
        if not self.kd:
            names.append("no_kd")
        if not self.fr:
            names.append("no_fr")
        if self.sampling != "lof":
            names.append(self.sampling)
        if self.frozen_encoder:
            names.append("frozen_encoder")
        return tuple(names)

    def needs_untrained_stage_data(self) -> bool:
        """Only feature replay reads an untrained stage's demonstrations (its buffer, filled in `finish_stage`):
        `no_fr` has no buffer, so a given or adopted stage 1 is not loaded (~1 GB of features on `small`)."""
        return self.fr

    # ---- hooks ---------------------------------------------------------------------------------------
    def prepare_stage(self, stage_index: int, policy: NavPolicy, stage_data: StageData) -> None:
        self.teacher = None
        if stage_index == 0:
            return
        if self.uses_kd:
            self.teacher = frozen_copy(policy.encoder)
            self._model_bytes = module_bytes(self.teacher)
        if self.frozen_encoder:
            self._encoder_requires_grad = {n: p.requires_grad for n, p in policy.encoder.named_parameters()}
            for parameter in policy.encoder.parameters():
                parameter.requires_grad_(False)

    def extra_loss(self, policy: NavPolicy, batch: Mapping[str, torch.Tensor], out: dict
                   ) -> tuple[torch.Tensor, dict[str, float]]:
        loss = out["logits"].new_zeros((), dtype=torch.float32)
        logs: dict[str, float] = {}
        if self.teacher is not None:
            with torch.no_grad():
                teacher_features = follow_device(self.teacher, out["features"].device)(batch)
            kd = feature_distillation_loss(out["features"], teacher_features, batch["mask"], self.kd_distance)
            loss = loss + self.lambda_kd * kd
            logs["kd_loss"] = kd.item()
        if self.fr and self.buffer is not None and len(self.buffer) and self.lambda_fr != 0:
            replay = self.sample_replay(policy, batch["mask"].shape[0]).to(out["logits"].device)
            fr = feature_replay_loss(policy, replay)
            loss = loss + self.lambda_fr * fr
            logs["fr_loss"] = fr.item()
        return loss, logs

    def sample_replay(self, policy: NavPolicy, batch_size: int) -> TensorDictBase:
        """A `[B, T]` batch of stored keyframe sequences for L_FR (on the CPU)."""
        if self.buffer is None or not len(self.buffer):
            raise StrategyError("the cnav feature buffer is empty (it fills after the first stage)")
        max_len = self.replay_max_len or getattr(policy.decoder, "max_len", None)
        return self.buffer.sample_sequences(self.replay_batch_size or batch_size, max_len=max_len)

    def finish_stage(self, stage_index: int, policy: NavPolicy, stage_data: StageData) -> None:
        self.teacher = None
        for name, parameter in policy.encoder.named_parameters():
            if name in self._encoder_requires_grad:
                parameter.requires_grad_(self._encoder_requires_grad[name])
        self._encoder_requires_grad = {}
        if self.fr:
            trajectories = sample_per_category(stage_data.iter_trajectories(), self.per_category,
                                               generator=self.generator)
            self.store(policy, trajectories, stage_index)

    # ---- buffer --------------------------------------------------------------------------------------
    def store(self, policy: NavPolicy, trajectories: list[TensorDictBase], stage_index: int) -> int:
        """Encode `trajectories` with the policy's current encoder f_k and store their keyframes; returns the
        number of frames kept. The buffer is rebuilt to exactly the new size (a memory-mapped torchrl
        storage writes its whole capacity when dumped)."""
        if not trajectories:
            return 0
        entries = [self._entry(policy, trajectory, stage_index) for trajectory in trajectories]
        kept = sum(int(self.selector(e["selection_features"]).numel()) for e in entries)
        before = len(self.buffer) if self.buffer is not None else 0
        self._rebuild(before + kept, self._entries())
        for entry in entries:
            self.buffer.extend(entry)
        if len(self.buffer) != before + kept:
            raise RuntimeError(f"feature buffer holds {len(self.buffer)} frames, expected {before + kept}")
        return kept

    def _entry(self, policy: NavPolicy, trajectory: TensorDictBase, stage_index: int) -> TensorDictBase:
        device = next(policy.parameters()).device
        training = policy.training
        policy.eval()
        with torch.no_grad():
            features = policy.encode(trajectory.to(device).unsqueeze(0))[0].float().cpu()
        policy.train(training)
        traj_id = self._next_traj_id
        self._next_traj_id += 1
        return FeatureBuffer.trajectory(
            features=features, action=trajectory.get("action").reshape(-1), category=trajectory_category(trajectory),
            stage=stage_index, traj_id=traj_id, selection_features=trajectory.get("rgb_feat").float(),
            prev_action=trajectory.get("prev_action").reshape(-1))

    def _entries(self) -> TensorDict | None:
        """The stored frames as an in-memory 1-D TensorDict (without torchrl's `index`)."""
        if self.buffer is None or not len(self.buffer):
            return None
        data = self.buffer.storage[: len(self.buffer)]
        return TensorDict({key: value.as_subclass(torch.Tensor).clone() for key, value in data.items()
                           if key != "index"}, batch_size=[len(self.buffer)])

    def _rebuild(self, capacity: int, entries: TensorDict | None,
                 counters: tuple[int, int, int] | None = None) -> None:
        old_dir = self._buffer_dir
        if counters is None and self.buffer is not None:
            writer = self.buffer.writer
            counters = (writer.trajectories_seen, writer.frames_seen, writer.frames_kept)
        self._buffer_dir = None
        if self.scratch_dir is not None:
            Path(self.scratch_dir).mkdir(parents=True, exist_ok=True)
            self._buffer_dir = Path(tempfile.mkdtemp(prefix="feature_buffer.", dir=self.scratch_dir))
        buffer = FeatureBuffer(max_size=max(1, capacity), selector="full", scratch_dir=self._buffer_dir,
                               generator=self.buffer_generator)
        if entries is not None and entries.numel():
            buffer.extend(entries)
        buffer.writer.selector = self.selector
        if counters is not None:
            buffer.writer.trajectories_seen, buffer.writer.frames_seen, buffer.writer.frames_kept = counters
        self.buffer = buffer
        if old_dir is not None:
            shutil.rmtree(old_dir, ignore_errors=True)

    def retention_ratio(self) -> float:
        """Frames kept / frames offered to the selector, over all stored trajectories (0 when none)."""
        if self.buffer is None or not self.buffer.writer.frames_seen:
            return 0.0
        return self.buffer.writer.frames_kept / self.buffer.writer.frames_seen

    def memory_bytes(self) -> int:
        return self.buffer.nbytes() if self.buffer is not None else 0

    # ---- state ---------------------------------------------------------------------------------------
    def extra_state(self) -> dict[str, Any]:
        entries = self._entries()
        writer = self.buffer.writer if self.buffer is not None else None
        return {
            "buffer": None if entries is None else entries.to_dict(),
            "buffer_counters": [writer.trajectories_seen, writer.frames_seen, writer.frames_kept] if writer else None,
            "buffer_generator": self.buffer_generator.get_state(),
            "next_traj_id": self._next_traj_id,
        }

    def load_extra_state(self, state: Mapping[str, Any]) -> None:
        self._next_traj_id = int(state["next_traj_id"])
        self.buffer_generator.set_state(state["buffer_generator"])
        self.buffer = None
        if state["buffer"] is not None:
            entries = TensorDict(state["buffer"], batch_size=[state["buffer"]["features"].shape[0]])
            self._rebuild(entries.shape[0], entries, tuple(state["buffer_counters"]))

"""The one hook interface every continual-learning method implements, and the data a stage hands to it.

A stage runner drives a strategy like this (stage indices start at 0, the paper's task k = index + 1)::

    for k, stage in enumerate(stages):                       # each a StageData
        strategy.before_stage(k, policy, stage)              # snapshot teachers, inject LoRA, freeze parts
        train_bc(policy, lambda: strategy.training_batches(stage, batch_size), epochs=epochs,
                 extra_loss=strategy.extra_loss)             # L_curr + the strategy's terms
        strategy.after_stage(k, policy, stage)               # merge weights, fold LoRA, fill buffers
        save_policy(run / f"stage_{k}" / "policy.pt", policy)
        strategy.save(run / f"stage_{k}" / "strategy")       # buffers included; resume = load both

After `after_stage` the policy is a plain `NavPolicy` (no adapters, every parameter trainable again), so the
stage checkpoint is loadable by `agents.bc.load_policy`. Teachers (previous model copies) are not saved:
`before_stage` of the next stage takes them from the policy checkpoint it is given, which is the same model.
Data Replay's stored trajectories are not saved either, only which ones they are: `before_stage` of the next
stage copies them again out of `stage_data.previous` (`CumulativeStageData`), the earlier stages' data.
Checkpoint between `after_stage` and the next `before_stage` only.

Also here: `StageData` (what a stage must offer), `InMemoryStageData` (a list of trajectories, for tests and
the tiny preset), and the helpers the strategies share (`MixedBatches`, `sample_per_category`; the batching of
one stage's trajectories, `TrajectoryBatches`, is `agents.batches`').
"""

from __future__ import annotations

import copy
import inspect
import json
import shutil
import tempfile
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, Protocol, runtime_checkable

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from agents.batches import SizedBatches, TrajectoryBatches
from agents.policy import NavPolicy
from cnav_sapien.fileio import replace_directory

STATE_FORMAT = "cnav-strategy/1"
MEMORY_KINDS: tuple[str, ...] = ("buffer", "raw_replay")
_RENAMED_HOOKS = {"_before_stage": "prepare_stage", "_after_stage": "finish_stage", "_extra_state": "extra_state",
                  "_load_extra_state": "load_extra_state"}
"""hooks of earlier versions: a subclass that still defines one would silently never be called"""


class StrategyError(ValueError):
    """A bad method, ablation or option name, or hooks called out of order; the message names the value."""


@runtime_checkable
class StageData(Protocol):
    """The training data of one continual stage, as the strategies read it.

    `iter_trajectories()` yields every demonstration trajectory of the stage once, each a `TensorDict` with
    `batch_size [L]` (all L steps valid) holding the policy's batch keys (`rgb_feat`, `depth_feat`, `gps`,
    `compass`, `prev_action`, `objectgoal`, `action`, and `bev_map` for bev; see `agents.policy`) plus
    `category` (long `[L]`, the goal category id, constant) and `traj_id` (long `[L]`, constant, unique
    within the stage). Tensors may live in memory maps; strategies copy what they keep. Called once per
    stage by `after_stage` of replay and cnav; order does not matter (sampling is seeded by the strategy).

    `batches(batch_size)` returns one epoch of shuffled, right-padded `[B, T]` batches of the stage's
    trajectories with the same keys plus `mask` (bool `[B, T]`, valid steps are a prefix of each row); the
    result must be cheap to create and support `len()` (number of batches) and `iter()`. It is called once
    per epoch; each call should reshuffle.
    """

    def iter_trajectories(self) -> Iterator[TensorDictBase]: ...

    def batches(self, batch_size: int) -> SizedBatches: ...


@runtime_checkable
class CumulativeStageData(StageData, Protocol):
    """A `StageData` that also reaches the earlier stages' data (only `joint` needs it).

    `previous`: the `StageData` of stages 0 .. k-1, oldest first (empty at stage 0). A runner builds it from
    the per-stage demo folders, so it needs no strategy state and survives a resume.
    """

    previous: Sequence[StageData]


def trajectory_category(trajectory: TensorDictBase) -> int:
    """The goal category id of one trajectory (`category`, else `objectgoal`, at its first step)."""
    key = "category" if "category" in trajectory.keys() else "objectgoal"
    return int(trajectory.get(key).reshape(-1)[0])


def detached_copy(trajectory: TensorDictBase) -> TensorDict:
    """A CPU, in-memory copy of a trajectory (memory-mapped or device tensors are copied out; nested keys kept)."""
    return trajectory.apply(lambda x: x.detach().to("cpu", copy=True).as_subclass(torch.Tensor), device="cpu")


class MixedBatches:
    """The batches of several sources in one epoch, in a random interleaving (a shuffled union of batches).

    Each source contributes `len(source)` batches; the order of sources is a random permutation drawn from
    `generator`, so every stretch of training sees the sources in proportion to their sizes.
    """

    def __init__(self, sources: Sequence[SizedBatches], *, generator: torch.Generator | None = None) -> None:
        self.sources = list(sources)
        self.generator = generator

    def __len__(self) -> int:
        return sum(len(source) for source in self.sources)

    def __iter__(self) -> Iterator[TensorDictBase]:
        labels = torch.cat([torch.full((len(s),), i, dtype=torch.long) for i, s in enumerate(self.sources)]
                           or [torch.empty(0, dtype=torch.long)])
        order = labels[torch.randperm(labels.numel(), generator=self.generator)].tolist()
        iterators = [iter(source) for source in self.sources]
        for i in order:
            batch = next(iterators[i], None)
            if batch is not None:
                yield batch


def sample_per_category(trajectories: Iterable[TensorDictBase], per_category: int, *,
                        generator: torch.Generator | None = None) -> list[TensorDict]:
    """Up to `per_category` trajectories of each category, drawn uniformly in one pass (reservoir sampling).

    The kept trajectories are copied (`detached_copy`) and returned grouped by category id, each group in
    the order the trajectories arrived.
    """
    return [trajectory for _, trajectory in sample_positions_per_category(trajectories, per_category,
                                                                           generator=generator)]


def sample_positions_per_category(trajectories: Iterable[TensorDictBase], per_category: int, *,
                                  generator: torch.Generator | None = None) -> list[tuple[int, TensorDict]]:
    """`sample_per_category` with each kept trajectory's position in `trajectories` (the same draws): what a
    strategy needs to refer to a kept trajectory instead of storing it (`ReplayStrategy`'s checkpoint)."""
    if per_category < 1:
        raise ValueError(f"per_category must be >= 1, got {per_category}")
    reservoirs: dict[int, list[tuple[int, TensorDict]]] = {}
    seen: dict[int, int] = {}
    for position, trajectory in enumerate(trajectories):
        category = trajectory_category(trajectory)
        n = seen.get(category, 0)
        seen[category] = n + 1
        kept = reservoirs.setdefault(category, [])
        if n < per_category:
            kept.append((position, detached_copy(trajectory)))
            continue
        slot = int(torch.randint(n + 1, (1,), generator=generator))
        if slot < per_category:
            kept[slot] = (position, detached_copy(trajectory))
    return [kept for category in sorted(reservoirs) for kept in sorted(reservoirs[category], key=lambda x: x[0])]


class InMemoryStageData:
    """A `CumulativeStageData` over trajectories held in memory (tests, tiny runs, notebooks).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from continual.strategies.base import InMemoryStageData
        >>> trajs = [TensorDict(action=torch.zeros(n, dtype=torch.long), category=torch.full((n,), n % 2),
        ...                     traj_id=torch.full((n,), n), batch_size=[n]) for n in (3, 5, 4)]
        >>> stage = InMemoryStageData(trajs, seed=0)
        >>> batches = stage.batches(2)
        >>> len(batches), sum(int(b["mask"].sum()) for b in batches)
        (2, 12)
    """

    def __init__(self, trajectories: Sequence[TensorDictBase], *, previous: Sequence[StageData] = (),
                 seed: int = 0) -> None:
        self.trajectories = list(trajectories)
        self.previous = list(previous)
        self.generator = torch.Generator().manual_seed(seed)

    def __len__(self) -> int:
        return len(self.trajectories)

    def iter_trajectories(self) -> Iterator[TensorDictBase]:
        return iter(self.trajectories)

    def batches(self, batch_size: int) -> TrajectoryBatches:
        return TrajectoryBatches(self.trajectories, batch_size, generator=self.generator)


def module_bytes(module: nn.Module | None) -> int:
    """Bytes of a module's parameters and buffers (a frozen copy's cost in the memory report)."""
    if module is None:
        return 0
    tensors = {id(t): t for t in [*module.parameters(), *module.buffers()]}
    return sum(t.numel() * t.element_size() for t in tensors.values())


def frozen_copy(module: nn.Module) -> nn.Module:
    """A deep copy in eval mode with no trainable parameter (a teacher)."""
    teacher = copy.deepcopy(module).eval()
    for parameter in teacher.parameters():
        parameter.requires_grad_(False)
    return teacher


def follow_device(module: nn.Module, device: torch.device) -> nn.Module:
    """Move a teacher to `device` if it is elsewhere (train_bc may move the policy after before_stage)."""
    first = next(iter(module.parameters()), None)
    if first is not None and first.device != device:
        module.to(device)
    return module


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of `values [B, T]` over the valid steps of `mask`; a zero that keeps the graph when none is valid."""
    mask = mask.bool()
    if not bool(mask.any()):
        return values.sum() * 0.0
    return values[mask].mean()


class Strategy:
    """Base class of the continual-learning methods: hooks around `agents.bc.train_bc` and a persistent state.

    A subclass sets `name` (the name it is registered under, `continual.strategies.register_strategy`), takes
    keyword-only constructor arguments stored as attributes of the same name (`options()` reads them back,
    `save` records them, `load_strategy` rebuilds the strategy from them; always accept `seed` and call
    `super().__init__(seed=seed)`), and overrides the hooks it needs:

    * `prepare_stage` (called by `before_stage`) and `finish_stage` (called by `after_stage`);
    * `extra_loss`, `training_batches` (every step, every epoch);
    * `memory_bytes` with `memory_kind`, `extra_state` / `load_extra_state` (what must survive a resume);
    * `first_stage_is_plain_bc` when its stage 0 is not plain behaviour cloning.

    The runner calls only the public methods `before_stage`, `training_batches`, `extra_loss`, `after_stage`,
    `save` / `load`; `before_stage` and `after_stage` check the stage order (stage k may start only after
    stages 0 .. k-1 completed; a resumed strategy knows which) around the subclass hooks.
    """

    name: ClassVar[str] = ""
    memory_kind: ClassVar[str | None] = None
    """which memory the method's `memory_bytes` is: "buffer" (features), "raw_replay" (trajectories), None"""
    uses_previous_stages: ClassVar[bool] = False
    """True when `training_batches` reads `stage_data.previous` (a `CumulativeStageData`)"""
    resume_free_options: ClassVar[tuple[str, ...]] = ("scratch_dir",)
    """options that may differ between the saved state and the strategy loading it (paths)"""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        renamed = [f"{old} (now {new})" for old, new in _RENAMED_HOOKS.items() if old in vars(cls)]
        if renamed:
            raise StrategyError(f"{cls.__name__} overrides hooks that were renamed: {', '.join(renamed)}")

    def __init__(self, *, seed: int = 0) -> None:
        self.seed = seed
        self.completed: list[int] = []
        self.active_stage: int | None = None
        self._model_bytes = 0
        self.generator = torch.Generator().manual_seed(seed)

    # ---- hooks ---------------------------------------------------------------------------------------
    def before_stage(self, stage_index: int, policy: NavPolicy, stage_data: StageData) -> None:
        """Prepare `policy` for training stage `stage_index` (0-based) on `stage_data`."""
        expected = self.completed[-1] + 1 if self.completed else 0
        if self.active_stage is not None:
            raise StrategyError(f"before_stage({stage_index}) while stage {self.active_stage} is still running "
                                f"(call after_stage({self.active_stage}) first)")
        if stage_index != expected:
            raise StrategyError(f"before_stage({stage_index}) but the {self.name} strategy has completed stages "
                                f"{self.completed} (expected stage {expected})")
        self.prepare_stage(stage_index, policy, stage_data)
        self.active_stage = stage_index

    def training_batches(self, stage_data: StageData, batch_size: int) -> SizedBatches:
        """Hook: one epoch of training batches, a sized iterable of `[B, T]` batches, asked for once per epoch
        (default: the stage's own `stage_data.batches(batch_size)`; `uses_previous_stages` for more)."""
        return stage_data.batches(batch_size)

    def extra_loss(self, policy: NavPolicy, batch: Mapping[str, torch.Tensor], out: dict
                   ) -> tuple[torch.Tensor, dict[str, float]]:
        """Hook: the method's term added to the BC loss at every training step, with the numbers to log;
        `out` is `policy(batch)` (`features`, `logits`). Default: zero and nothing logged."""
        return out["logits"].new_zeros(()), {}

    def after_stage(self, stage_index: int, policy: NavPolicy, stage_data: StageData) -> None:
        """Finish stage `stage_index`: leave `policy` a plain NavPolicy and update what the method keeps."""
        if self.active_stage != stage_index:
            raise StrategyError(f"after_stage({stage_index}) but the running stage is {self.active_stage}")
        self.finish_stage(stage_index, policy, stage_data)
        self.active_stage = None
        self.completed.append(stage_index)

    def prepare_stage(self, stage_index: int, policy: NavPolicy, stage_data: StageData) -> None:
        """Hook: called by `before_stage` once the stage order is checked, before stage `stage_index`
        (0-based) trains on `stage_data`; the default does nothing.

        May change `policy` in place (inject adapters, freeze parameters: `after_stage` must undo what is
        not a plain NavPolicy) and the strategy's own attributes (snapshot a teacher from `policy`, which after
        a resume is the previous stage's checkpoint). Must not change `stage_data`.
        """

    def finish_stage(self, stage_index: int, policy: NavPolicy, stage_data: StageData) -> None:
        """Hook: called by `after_stage` once stage `stage_index` has trained, before the stage counts as
        completed and the runner evaluates and saves `policy` and the strategy; the default does nothing.

        May change `policy`'s weights (merge, fold adapters) and must leave it a plain NavPolicy of the same
        architecture (the checkpoint is loaded without the strategy); may fill what the method keeps
        (buffers, stored trajectories: read `stage_data.iter_trajectories()`, sample with `self.generator`)
        and drop what it held only while training (teachers).
        """

    def first_stage_is_plain_bc(self) -> bool:
        """Hook: whether stage 0 trains exactly plain behaviour cloning (no teacher, buffer, adapter or frozen
        part: the stage's own batches and no extra loss), so that a run may adopt another run's first stage
        (`RunConfig.first_stage_from`, `first_stage_policy`, the benchmark's `share_first_stage`): the runner
        then skips training stage 0 and calls `before_stage(0)` / `after_stage(0)` on the adopted policy, so
        `finish_stage` still fills what the method keeps. True for every method here but LoRA without
        `first_stage_full`; a subclass that changes what stage 0 trains must return False (adoption is then
        refused with one line). `tests/test_strategies.py::test_first_stage_of_every_method_is_plain_bc`
        checks the claim bitwise for every registered method."""
        return True

    def needs_untrained_stage_data(self) -> bool:
        """Whether a stage the runner does not train (stage 1 given as a checkpoint or adopted from another
        run) must still load its demonstrations: a method that keeps them (`memory_kind`: replay's
        trajectories, cnav's feature buffer, filled in `finish_stage`) or trains on earlier stages' data
        (`uses_previous_stages`: joint) does. The others (finetune, LwF, merge, LoRA) get `stage_data=None`
        in that stage's hooks, which saves a fresh machine collecting and encoding ~100k frames (~36 min of
        a `small` run) that nothing reads."""
        return self.memory_kind is not None or self.uses_previous_stages

    def needs_finished_stage_data(self) -> bool:
        """Whether a resumed run must load the demonstrations of a stage it finished before the interruption:
        a method whose later stages train on earlier stages' data (`uses_previous_stages`: joint) or whose
        checkpoint refers to them (replay's stored trajectories, copied again out of `stage_data.previous`)
        does. Every other method continues from the last finished stage's policy and strategy state alone
        (cnav's feature buffer is in that state), so a fresh machine resuming at stage 4 does not collect and
        encode stages 1-3 again (~60 min of a `small` run) for nothing."""
        return self.uses_previous_stages

    # ---- memory report -------------------------------------------------------------------------------
    def memory_bytes(self) -> int:
        """Bytes of the data the method keeps between stages (buffer, stored trajectories); 0 by default."""
        return 0

    def model_bytes(self) -> int:
        """Bytes of the previous-model copy the method holds while training (LwF, merge, cnav's encoder)."""
        return self._model_bytes

    def memory_report(self) -> dict[str, int]:
        """`{"buffer_bytes", "raw_replay_bytes", "model_bytes"}` for `results.json`'s memory entry."""
        stored = self.memory_bytes()
        return {"buffer_bytes": stored if self.memory_kind == "buffer" else 0,
                "raw_replay_bytes": stored if self.memory_kind == "raw_replay" else 0,
                "model_bytes": self.model_bytes()}

    # ---- persistence ---------------------------------------------------------------------------------
    def options(self) -> dict[str, Any]:
        """The constructor's keyword arguments (JSON-serialisable), as this instance was built."""
        params = inspect.signature(type(self).__init__).parameters
        return {name: getattr(self, name) for name, p in params.items() if p.kind is p.KEYWORD_ONLY}

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue after the completed stages (tensors, lists, numbers, strings)."""
        if self.active_stage is not None:
            raise StrategyError(f"state_dict() during stage {self.active_stage}: checkpoint after after_stage")
        return {"format": STATE_FORMAT, "method": self.name, "options": self.options(),
                "completed": list(self.completed), "model_bytes": self._model_bytes,
                "generator": self.generator.get_state(), **self.extra_state()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if state.get("format") != STATE_FORMAT:
            raise StrategyError(f"not a {STATE_FORMAT} strategy state (format {state.get('format')!r})")
        if state["method"] != self.name:
            raise StrategyError(f"strategy state of method {state['method']!r} cannot load into {self.name!r}")
        saved = {k: v for k, v in state["options"].items() if k not in self.resume_free_options}
        mine = {k: v for k, v in self.options().items() if k not in self.resume_free_options}
        if saved != mine:
            changed = sorted(k for k in saved.keys() | mine.keys() if saved.get(k) != mine.get(k))
            raise StrategyError(f"{self.name} state was saved with other options: "
                                + ", ".join(f"{k}={saved.get(k)!r} (here {mine.get(k)!r})" for k in changed))
        self.completed = [int(k) for k in state["completed"]]
        self.active_stage = None
        self._model_bytes = int(state["model_bytes"])
        self.generator.set_state(state["generator"])
        self.load_extra_state(state)

    def extra_state(self) -> dict[str, Any]:
        """Hook: what `state_dict` saves besides the options, completed stages and generator (buffers, stored
        trajectories), as tensors, lists, numbers and strings that `torch.load(weights_only=True)` reads
        back; keys other than those of `Strategy.state_dict`. The default: nothing."""
        return {}

    def load_extra_state(self, state: Mapping[str, Any]) -> None:
        """Hook: restore what `extra_state` saved, from the whole `state`; the default does nothing."""

    def save(self, directory: str | Path) -> Path:
        """Write `strategy.json` (method, options, completed stages, memory) and `state.pt` into `directory`,
        replacing it only once the new copy is complete."""
        directory = Path(directory).absolute()
        directory.parent.mkdir(parents=True, exist_ok=True)
        state = self.state_dict()
        summary = {"format": STATE_FORMAT, "method": self.name, "options": self.options(),
                   "completed": self.completed, "memory": self.memory_report()}
        staging = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
        try:
            torch.save(state, staging / "state.pt")
            (staging / "strategy.json").write_text(json.dumps(summary, indent=2) + "\n")
            replace_directory(staging, directory)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
        return directory

    def load(self, directory: str | Path) -> None:
        """Load the state `save` wrote into this strategy (built with the same method)."""
        path = Path(directory) / "state.pt"
        if not path.is_file():
            raise StrategyError(f"strategy state {path} not found")
        self.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))

    def __repr__(self) -> str:
        args = ", ".join(f"{key}={value!r}" for key, value in self.options().items())
        return f"{type(self).__name__}({args})"


def read_summary(directory: str | Path) -> dict[str, Any]:
    """The `strategy.json` that `Strategy.save` wrote (method, options, completed stages, memory)."""
    path = Path(directory) / "strategy.json"
    if not path.is_file():
        raise StrategyError(f"strategy summary {path} not found")
    summary = json.loads(path.read_text())
    if summary.get("format") != STATE_FORMAT:
        raise StrategyError(f"{path} is not a {STATE_FORMAT} file")
    return summary

"""Reference policies without learning, with `NavPolicy`'s rollout interface, for `evaluate_policy`.

- `RandomPolicy`: each step `stop` with probability `stop_prob` (default 0.02, so an episode lasts about
  50 steps), otherwise one of move_forward / turn_left / turn_right uniformly. Why not uniform over all six
  actions: one `stop` in six would end most episodes within a few steps, and look_up / look_down never
  move the agent; this is the chance level of a policy that wanders and stops at a random time.
- `ForwardUntilBlockedPolicy`: move_forward until the position stops changing (a refused move: gps equal
  to the gps before the move), then turn a random number (1 .. `max_turns`, default 6) of 30-degree steps
  in a random direction and go forward again. It never calls `stop` unless `stop_after` is given (then
  `stop` follows `stop_after` other actions), so by default its SR is 0 and its SoftSPL / final distance
  measure how far blind exploration gets.
- `ExpertPolicy`: plays the env's privileged shortest-path expert (`expert_action`, requested through
  `needs_expert`); an oracle whose SR should be 100, which validates the evaluation loop.
- `FrontierPolicy` (name `frontier`): the zero-shot map agent, one `agents.frontier.FrontierExplorer` per
  episode: frontier exploration on its own open3d map and the frozen goal detector (the paper's VLFM row).

Randomness is per episode: the generator of each batch slot is seeded from the policy's `seed` and the
slot's `episode_seed` (set by `evaluate_policy`; the slot index when absent), so results do not depend on
how episodes are batched or spread over workers. Logits are one-hot on the chosen action (argmax plays it).

Examples:
    >>> import torch
    >>> from agents.baselines import RandomPolicy
    >>> policy = RandomPolicy(seed=0)
    >>> step = {"gps": torch.zeros(2, 2), "prev_action": torch.full((2,), 6)}
    >>> logits, state = policy.act(step, policy.initial_state(2))
    >>> logits.shape
    torch.Size([2, 6])
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np
import torch

from cnav_sapien.constants import MOVE_FORWARD, NUM_ACTIONS, STOP, TURN_LEFT, TURN_RIGHT

from .frontier import BLOCKED_EPS_M, FrontierConfig, FrontierExplorer, GoalCue
from .point_map import MapError


class BaselineError(ValueError):
    """An unknown baseline or a bad baseline argument."""


def _one_hot(actions: list[int]) -> torch.Tensor:
    logits = torch.zeros(len(actions), NUM_ACTIONS)
    logits[torch.arange(len(actions)), torch.tensor(actions, dtype=torch.long)] = 1.0
    return logits


def _rngs(seed: int, step_obs: Mapping[str, torch.Tensor], batch: int) -> list[np.random.Generator]:
    slots = step_obs.get("episode_seed")
    ids = [int(s) for s in slots.reshape(-1).tolist()] if slots is not None else list(range(batch))
    return [np.random.default_rng([int(seed), i]) for i in ids]


class BaselinePolicy:
    """Shared plumbing: a name, no features, `spec()` for worker processes, no-op `eval` / `train`."""

    name = "baseline"
    arch = "baseline"
    needs_features = False
    needs_expert = False
    training = False

    def spec(self) -> dict[str, Any]:
        return {"name": self.name, "kwargs": self.kwargs()}

    @property
    def label(self) -> str:
        """The name with the arguments, e.g. `forward(seed=0, max_turns=6, stop_after=50)` (result tables)."""
        args = ", ".join(f"{k}={v}" for k, v in self.kwargs().items())
        return f"{self.name}({args})" if args else self.name

    def kwargs(self) -> dict[str, Any]:
        return {}

    def eval(self) -> BaselinePolicy:
        return self

    def train(self, mode: bool = True) -> BaselinePolicy:
        return self


@dataclass
class _RandomState:
    rngs: list[np.random.Generator] | None = None


class RandomPolicy(BaselinePolicy):
    """Stop with probability `stop_prob`, else a uniform move (forward, left, right); see the module docstring."""

    name = arch = "random"
    MOVES = (MOVE_FORWARD, TURN_LEFT, TURN_RIGHT)

    def __init__(self, seed: int = 0, stop_prob: float = 0.02):
        if not 0.0 <= stop_prob <= 1.0:
            raise BaselineError(f"stop_prob {stop_prob} outside [0, 1]")
        self.seed = int(seed)
        self.stop_prob = float(stop_prob)

    def kwargs(self) -> dict[str, Any]:
        return {"seed": self.seed, "stop_prob": self.stop_prob}

    def initial_state(self, batch_size: int) -> _RandomState:
        return _RandomState()

    def act(self, step_obs: Mapping[str, torch.Tensor], state: _RandomState) -> tuple[torch.Tensor, _RandomState]:
        batch = int(step_obs["gps"].shape[0])
        rngs = state.rngs if state.rngs is not None else _rngs(self.seed, step_obs, batch)
        actions = []
        for rng in rngs:
            stop = rng.random() < self.stop_prob
            move = self.MOVES[int(rng.integers(len(self.MOVES)))]
            actions.append(STOP if stop else move)
        return _one_hot(actions), _RandomState(rngs)


@dataclass
class _ForwardState:
    t: int = 0
    rngs: list[np.random.Generator] | None = None
    last_gps: torch.Tensor | None = None
    turns_left: list[int] = field(default_factory=list)
    turn_action: list[int] = field(default_factory=list)


class ForwardUntilBlockedPolicy(BaselinePolicy):
    """Forward until a move is refused, then a random turn; `stop` only after `stop_after` actions."""

    name = arch = "forward"

    def __init__(self, seed: int = 0, max_turns: int = 6, stop_after: int | None = None):
        if max_turns < 1:
            raise BaselineError(f"max_turns {max_turns} must be >= 1")
        if stop_after is not None and stop_after < 0:
            raise BaselineError(f"stop_after {stop_after} must be >= 0 (or None: never stop)")
        self.seed = int(seed)
        self.max_turns = int(max_turns)
        self.stop_after = stop_after

    def kwargs(self) -> dict[str, Any]:
        return {"seed": self.seed, "max_turns": self.max_turns, "stop_after": self.stop_after}

    def initial_state(self, batch_size: int) -> _ForwardState:
        return _ForwardState(turns_left=[0] * batch_size, turn_action=[TURN_LEFT] * batch_size)

    def act(self, step_obs: Mapping[str, torch.Tensor], state: _ForwardState) -> tuple[torch.Tensor, _ForwardState]:
        gps = step_obs["gps"].detach().float().cpu()
        prev = step_obs["prev_action"].reshape(-1).tolist()
        batch = gps.shape[0]
        rngs = state.rngs if state.rngs is not None else _rngs(self.seed, step_obs, batch)
        turns_left, turn_action = list(state.turns_left), list(state.turn_action)
        actions = []
        for k in range(batch):
            if self.stop_after is not None and state.t >= self.stop_after:
                actions.append(STOP)
                continue
            blocked = (state.last_gps is not None and prev[k] == MOVE_FORWARD
                       and float((gps[k] - state.last_gps[k]).norm()) < BLOCKED_EPS_M)
            if blocked and turns_left[k] == 0:
                turns_left[k] = int(rngs[k].integers(1, self.max_turns + 1))
                turn_action[k] = TURN_LEFT if rngs[k].random() < 0.5 else TURN_RIGHT
            if turns_left[k] > 0:
                turns_left[k] -= 1
                actions.append(turn_action[k])
            else:
                actions.append(MOVE_FORWARD)
        return _one_hot(actions), _ForwardState(t=state.t + 1, rngs=rngs, last_gps=gps.clone(),
                                                turns_left=turns_left, turn_action=turn_action)


class ExpertPolicy(BaselinePolicy):
    """Plays `step_obs["expert_action"]` (the env's shortest-path expert): the evaluation loop's oracle."""

    name = arch = "expert"
    needs_expert = True

    def initial_state(self, batch_size: int) -> None:
        return None

    def act(self, step_obs: Mapping[str, torch.Tensor], state: None) -> tuple[torch.Tensor, None]:
        if "expert_action" not in step_obs:
            raise BaselineError("ExpertPolicy needs 'expert_action' in the observations (env expert_observation=True)")
        return _one_hot([int(a) for a in step_obs["expert_action"].reshape(-1).tolist()]), None


@dataclass
class _FrontierState:
    explorers: list[FrontierExplorer] = field(default_factory=list)


class FrontierPolicy(BaselinePolicy):
    """`FrontierExplorer`s for a batch of episodes, with the rollout interface of `agents.evaluation`
    (`initial_state` / `act`, `needs_features`, `needs_depth`, `spec()` for worker processes).

    The goal detector is the one fitted beside `backbones_dir` (default: the shipped default backbones), so
    `evaluate_policy` must encode frames with those same backbones; `detector=False` explores without it and
    never stops on a goal (a check of the explorer alone).
    """

    name = arch = "frontier"
    needs_depth = True

    def __init__(self, backbones_dir: str | None = None, detector: bool = True, pointcloud_dir: str | None = None,
                 **config: Any):
        known = {f.name for f in fields(FrontierConfig)}
        unknown = sorted(set(config) - known)
        if unknown:
            raise MapError(f"unknown frontier option(s) {', '.join(unknown)} (expected: {', '.join(sorted(known))})")
        self.config = FrontierConfig(**config)
        self.detector_on = bool(detector)
        self.needs_features = self.detector_on
        self.pointcloud_dir = None if pointcloud_dir is None else str(pointcloud_dir)
        self.backbones_dir = None if backbones_dir is None else str(backbones_dir)
        self.detector = self._load_detector() if self.detector_on else None

    def _load_detector(self):
        from .goal_cues import GoalDetector, load_goal_detector
        from .pretrain import DEFAULT_BACKBONES_DIR

        return GoalDetector.from_heads(load_goal_detector(self.backbones_dir or DEFAULT_BACKBONES_DIR))

    def kwargs(self) -> dict[str, Any]:
        return {"backbones_dir": self.backbones_dir, "detector": self.detector_on,
                "pointcloud_dir": self.pointcloud_dir, **asdict(self.config)}

    @property
    def label(self) -> str:
        return f"frontier(scoring={self.config.scoring}, detector={self.detector_on})"

    def initial_state(self, batch_size: int) -> _FrontierState:
        return _FrontierState([FrontierExplorer(self.config) for _ in range(batch_size)])

    def _cues(self, step_obs: Mapping[str, torch.Tensor]) -> list[GoalCue] | None:
        if self.detector is None:
            return None
        rgb, depth = step_obs["rgb_feat"].float(), step_obs["depth_feat"].float()
        with torch.inference_mode():
            v = self.detector.cue_vector(torch.cat([rgb, depth], dim=-1), torch.zeros(len(rgb), 0),
                                         step_obs["objectgoal"].reshape(-1)).cpu().numpy()
        return [GoalCue.from_cue_vector(r) for r in v]

    def act(self, step_obs: Mapping[str, torch.Tensor], state: _FrontierState) -> tuple[torch.Tensor, _FrontierState]:
        depth = step_obs["depth"].detach().float().cpu().numpy()
        gps = step_obs["gps"].detach().float().cpu().numpy()
        yaw = step_obs["compass"].detach().float().cpu().reshape(-1).numpy()
        tilt = step_obs["tilt"].detach().float().cpu().reshape(-1).numpy()
        active = step_obs.get("active")
        active = [True] * len(gps) if active is None else [bool(a) for a in active.reshape(-1).tolist()]
        cues = self._cues(step_obs)
        logits = torch.zeros(len(gps), NUM_ACTIONS)
        for k, explorer in enumerate(state.explorers):
            action = STOP
            if active[k]:
                action = explorer.step(depth[k], gps[k], float(yaw[k]), float(tilt[k]),
                                       None if cues is None else cues[k])
            logits[k, action] = 1.0
        return logits, state

    def finish_episodes(self, state: _FrontierState, episode_ids: Sequence[str], successes: Sequence[bool]) -> None:
        """Write each episode's map pictures (`--pointcloud-dir`), named by episode id."""
        if self.pointcloud_dir is None:
            return
        for explorer, episode_id, success in zip(state.explorers, episode_ids, successes, strict=False):
            title = f"{episode_id}: {'success' if success else 'failure'} ({explorer.outcome}, {explorer.t} steps)"
            explorer.write_pictures(self.pointcloud_dir, episode_id, title)


BASELINES: dict[str, type[BaselinePolicy]] = {
    "random": RandomPolicy, "forward": ForwardUntilBlockedPolicy, "expert": ExpertPolicy, "frontier": FrontierPolicy}


def make_baseline(name: str, **kwargs: Any) -> BaselinePolicy:
    """The baseline `name` (one of BASELINES) built with `kwargs`."""
    if name not in BASELINES:
        raise BaselineError(f"unknown baseline {name!r} (expected one of: {', '.join(BASELINES)})")
    try:
        return BASELINES[name](**kwargs)
    except TypeError as e:
        raise BaselineError(f"bad arguments for baseline {name!r}: {e}") from None
    except MapError as e:
        raise BaselineError(f"bad arguments for baseline {name!r}: {e}") from None

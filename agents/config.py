"""The option groups that the stage runner (`continual.runner.RunConfig`), single-stage training
(`agents.single_stage.SingleStageConfig`) and DAgger (`agents.dagger.DaggerConfig`) share: which
demonstrations (`DataOptions`), how a policy is trained (`TrainOptions`, and `BcOptions` for a policy trained
from scratch), how it is evaluated (`EvalOptions`) and how evaluation picks its actions (`DecodingOptions`).

Each option is declared once, with its help text: the configurations inherit the groups (their fields stay
flat, so `cfg.lr`, `config.json` and the flags keep their names) and the scripts parse the configurations
with tyro directly, so every field is a flag (`--lr`, `--library`, `--torch-threads`, `--eval-max-steps`).
A field's docstring is its `--help` text; tyro prints the default after it, so the docstrings say what a
`None` means and never repeat the default.

Field order is `--help` order: a configuration lists its own core options (arch, method ...) in a base class
named last, so that they come first (dataclasses collect fields from the last base to the first).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, make_dataclass
from typing import Annotated

import tyro


@dataclass
class DataOptions:
    """Which demonstrations a stage trains on."""

    split: str = "hm3d"
    """category split: hm3d (3/1/1/1 categories per stage) or mp3d (12/3/3/3)"""
    preset: str = "tiny"
    """tiny (minutes), small (CPU benchmark), paper (GPU scale): cnav_sapien.presets"""
    demo_noise: float | None = None
    """DART noise of the demonstrations collected when missing (None: the preset's, small 0.2; collected ones
    must have the same)"""
    demo_expert: str = "shortest"
    """who acted in the demonstrations: shortest (shortest-path expert) or search (looks for the goal
    room by room first; stored in data/demos_search)"""
    collect_workers: int = 1
    """worker processes collecting demonstrations (DAgger: rolling out the policy)"""
    library: str | None = None
    """furniture library of the houses (None: the shipped SH3D library)"""


@dataclass
class TrainOptions:
    """How a policy is trained on a stage (behaviour cloning)."""

    epochs: int | None = None
    """epochs over the stage's training data (None: the preset's)"""
    batch_size: int | None = None
    """trajectories per batch (None: the preset's; the paper's 32 for small and paper)"""
    lr: float | None = None
    """peak learning rate (None: the paper's, 1e-4 for llm, 3e-4 otherwise)"""
    length_buckets: int = 0
    """sort training batches by trajectory length in groups of this many batches (0: off): far less padding
    with long-tailed lengths such as the searching expert's"""
    backbones: str | None = None
    """backbone weights folder (None: assets/backbones_efficientnet; the small CNNs: assets/backbones)"""
    torch_threads: int = 1
    """torch threads (2 are 1.6x faster on an idle 2-core machine, ~100x slower when it is shared)"""


@dataclass
class BcOptions:
    """Training a fresh policy (the runner and single-stage training; DAgger starts from a checkpoint)."""

    max_train_steps: int | None = None
    """cap on optimiser steps per stage (None: the preset's cap, if any)"""
    random_start: float = 0.0
    """probability that a training trajectory starts at a random frame, pose re-expressed from there (0: off)"""
    policy_overrides: Annotated[dict, tyro.conf.Suppress] = field(default_factory=dict)
    """`PolicyConfig` fields that differ from the paper's (from the command line: `PolicyOptions`)"""


@dataclass
class EvalOptions:
    """How a policy is evaluated in unseen houses."""

    eval_workers: int = 1
    """worker processes evaluating episodes"""
    eval_episodes_per_category: int | None = None
    """evaluate at most this many episodes per category (None: all of the preset's)"""
    eval_max_steps: int | None = None
    """actions per evaluation episode at most (None: the preset's)"""


@dataclass
class DecodingOptions:
    """How evaluation picks the policy's actions."""

    decoding: str = "greedy"
    """how evaluation picks the policy's actions: greedy (argmax, the paper's) or sample (softmax(logits /
    temperature), seeded per episode)"""
    temperature: float = 1.0
    """softmax temperature of --decoding sample"""
    stop_threshold: float = 0.0
    """evaluation takes stop only where its probability is at least this (0: never overrides; choose it on
    validation houses)"""
    stop_gate: float = 0.0
    """evaluation takes stop only where the policy's goal detector gives the goal p(visible) >= this in the
    current frame (needs --goal-cues; 0: never overrides; choose it on validation houses)"""
    stop_distance: float = 0.0
    """evaluation takes stop only where the policy's goal detector puts the goal at most this many metres away
    in the current frame (needs --goal-cues; 0: never overrides; choose it on validation houses)"""
    stop_approach: float = 0.0
    """where the policy takes stop but its goal detector puts the goal more than this many metres away,
    evaluation walks forward until the detector puts it within this, at most APPROACH_STEPS steps, then stops
    (needs --goal-cues; 0: never overrides; choose it on validation houses)"""
    stop_walk: float = 0.0
    """where the policy takes stop with the goal (its goal detector's sighting, placed on the agent's own depth
    map) farther than this many metres, evaluation first walks there around obstacles on that map
    (`agents.stop_walk`, at most WALK_STEPS actions), then stops (needs --goal-cues; 0: never overrides;
    choose it on validation houses)"""

    def decoding_kwargs(self) -> dict:
        """The decoding fields by name (what `config.json` and `EvalResult` store), also on a configuration
        that inherits this group."""
        return {f.name: getattr(self, f.name) for f in fields(DecodingOptions)}

    def decoding_options(self) -> DecodingOptions:
        """This group alone, as the rollout takes it (`evaluate_policy(..., decoding_options=...)`): one object
        passed down evaluation, DAgger and the workers, so a new decoding option is one field here."""
        return DecodingOptions(**self.decoding_kwargs())

    @property
    def uses_detector(self) -> bool:
        """Whether a stop rule reads the policy's goal detector (so the policy needs goal cues)."""
        return self.stop_gate > 0 or self.stop_distance > 0 or self.stop_approach > 0 or self.stop_walk > 0


@dataclass
class PolicyOptions:
    """The command line's `PolicyConfig` options; `policy_overrides()` fills `BcOptions.policy_overrides`."""

    feature_dropout: float = 0.0
    """dropout on the cached backbone features in the encoder while training (0: the paper's encoder)"""
    progress_loss: float = 0.0
    """weight of an auxiliary goal-proximity loss on the encoder's features (0: off, the paper's objective)"""
    goal_cues: bool = False
    """add the frozen goal detector's answer for the goal (visible? how far? which side?) to the encoder
    (needs scripts/fit_goal_detector.py's output beside the backbones; off: the paper's encoder)"""
    attention_dropout: float | None = None
    """dropout on the attention probabilities of a new transformer / bev policy (None: the decoder's dropout,
    0.1; 0: torch's fused attention, ~1.3x faster bev training on a CPU); a loaded checkpoint keeps its own"""

    def policy_overrides(self) -> dict:
        """The `PolicyConfig` fields these options change, only where they differ from the defaults (so a run
        without them keeps the identity of run folders written before the options existed)."""
        given = {"feature_dropout": self.feature_dropout, "progress_loss": self.progress_loss,
                 "goal_cues": self.goal_cues}
        overrides = {k: v for k, v in given.items() if v}
        if self.attention_dropout is not None:  # 0.0 is a choice here, not the default
            overrides["attention_dropout"] = self.attention_dropout
        return overrides


def cli_config(config_type: type, *extras: type, args: list[str] | None = None, description: str | None = None):
    """Parse `config_type` (a configuration built of the groups above), a script's own option dataclasses
    (`extras`) and, where the configuration has `policy_overrides`, the `PolicyOptions`, all as flat flags
    (`--arch`, `--lr`, `--goal-cues`). Returns the configuration with its `policy_overrides` filled, or
    (configuration, *extras' values) when `extras` are given."""
    with_policy = "policy_overrides" in {f.name for f in fields(config_type)}
    parts = [config_type, *extras, *([PolicyOptions] if with_policy else [])]
    flat = (tyro.conf.OmitArgPrefixes, tyro.conf.arg(name=""))
    cli_type = make_dataclass("Options", [(f"part{i}", Annotated[(t, *flat)]) for i, t in enumerate(parts)])
    parsed = tyro.cli(cli_type, args=args, description=description or config_type.__doc__)
    values = [getattr(parsed, f"part{i}") for i in range(len(parts))]
    if with_policy:
        values[0].policy_overrides = values.pop().policy_overrides()
    return tuple(values) if extras else values[0]

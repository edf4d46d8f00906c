"""The paper's training and continual-learning hyper-parameters, and how long each preset trains.

Why here and not in `cnav_sapien`: the simulator package describes houses, episodes and demonstrations; how a
policy is trained (learning rates, epochs, batch sizes, loss weights, LoRA rank, replay budget, LOF) belongs to
the agents and the continual strategies, which both import this module (`continual -> agents -> cnav_sapien`).
One module, so that a single edit changes a hyper-parameter everywhere and runs log them verbatim
(`continual.runner` writes `asdict(PAPER)` into every `config.json`).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PaperHyperParams:
    """Training and continual-learning hyper-parameters of C-Nav (paper Sec. 5.1 and appendix B)."""

    inflection_gamma: float = 3.48
    lr: float = 3e-4
    lr_llm: float = 1e-4
    weight_decay_llm: float = 0.1
    warmup_steps: int = 1000
    batch_size: int = 32
    epochs: int = 25
    lambda_kd: float = 5.0
    lambda_fr: float = 5.0
    lwf_coef: float = 0.2
    merge_current: float = 0.7
    merge_previous: float = 0.3
    lora_rank: int = 16
    lora_alpha: int = 32
    lora_dropout: float = 0.1
    replay_per_category: int = 80
    keyframe_ratio: float = 0.5
    lof_threshold: float = 1.0
    lof_k: int = 20
    transformer_layers: int = 4
    transformer_dropout: float = 0.1
    lstm_layers: int = 2
    # encoder projection sizes: rgb, depth, pose, previous action, goal
    proj_dims: tuple[int, int, int, int, int] = (256, 128, 64, 32, 32)
    # LLM variant: rgb, depth, pose, previous action (= 896, Qwen2-0.5B's hidden size)
    proj_dims_llm: tuple[int, int, int, int] = (400, 400, 64, 32)


PAPER = PaperHyperParams()


@dataclass(frozen=True)
class TrainingSchedule:
    """How long a preset trains a stage and how much it replays; the houses, episodes and demonstrations of the
    same preset name are `cnav_sapien.presets.Preset`."""

    epochs: int
    replay_per_category: int  # p: raw trajectories (replay) / feature trajectories (C-Nav) kept per category
    batch_size: int = PAPER.batch_size  # trajectories per BC batch
    max_train_steps: int | None = None  # cap on optimiser steps per stage (None: epochs decide)


SCHEDULES: dict[str, TrainingSchedule] = {
    "tiny": TrainingSchedule(epochs=20, replay_per_category=3, batch_size=8, max_train_steps=40),
    "small": TrainingSchedule(epochs=PAPER.epochs, replay_per_category=20),
    "small_x3": TrainingSchedule(epochs=PAPER.epochs, replay_per_category=20),
    "paper": TrainingSchedule(epochs=PAPER.epochs, replay_per_category=PAPER.replay_per_category),
}


def training_schedule(preset: str) -> TrainingSchedule:
    """The training schedule of the preset named `preset` (`tiny`, `small`, `small_x3`, `paper`)."""
    if preset not in SCHEDULES:
        raise ValueError(f"no training schedule for preset {preset!r} (expected one of: {', '.join(SCHEDULES)})")
    return SCHEDULES[preset]

"""Command-line options that several scripts share, as dataclass mixins for their tyro `Args`.

Why: train_policy.py, run_stages.py, run_benchmark.py and evaluate_policy.py took the same decoding,
demonstration and policy options, each with its own copy of the help text; a fix in one drifted from the
others. A script's `Args` inherits the groups it needs (flags keep their names: `--decoding`, `--goal-cues`).
Plain dataclasses only, so `--help` stays fast.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class DecodingOptions:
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

    def decoding_kwargs(self) -> dict:
        return {"decoding": self.decoding, "temperature": self.temperature, "stop_threshold": self.stop_threshold,
                "stop_gate": self.stop_gate}


@dataclass
class DemoOptions:
    demo_noise: float | None = None
    """DART noise of the demonstrations collected when missing (default: the preset's, small 0.2; collected
    ones must have the same)"""
    demo_expert: str = "shortest"
    """who acted in the demonstrations: shortest (shortest-path expert) or search (looks for the goal room by
    room first; stored in data/demos_search)"""


@dataclass
class TrainingOptions:
    backbones: str | None = None
    """folder of backbone weights (default: assets/backbones_efficientnet, EfficientNet-Lite0 + the small depth CNN;
    the small CNNs: assets/backbones)"""
    length_buckets: int = 0
    """sort training batches by trajectory length in groups of this many batches (0: off): far less padding
    with long-tailed lengths such as the searching expert's"""
    feature_dropout: float = 0.0
    """dropout on the cached backbone features in the encoder while training (0: the paper's encoder)"""
    progress_loss: float = 0.0
    """weight of an auxiliary goal-proximity loss on the encoder's features (0: off, the paper's objective)"""
    goal_cues: bool = False
    """add the frozen goal detector's answer for the goal (visible? how far? which side?) to the encoder
    (needs scripts/fit_goal_detector.py's output beside the backbones; off: the paper's encoder)"""

    def policy_overrides(self) -> dict:
        """The `PolicyConfig` fields these options change, only where not default (`continual.runner`)."""
        from agents.training import policy_overrides

        return policy_overrides(feature_dropout=self.feature_dropout, progress_loss=self.progress_loss,
                                goal_cues=self.goal_cues)

"""A policy ensemble: several trained checkpoints acting as one policy in a rollout.

Why: behaviour cloning's errors in unseen houses compound, and independently trained policies make different
ones (seeds and data regimes succeed in different episodes). Their distributions are combined at every step
(`COMBINES`: a mixture, as deep ensembles do, Lakshminarayanan et al. 2017; or a product of experts). Unlike a
weight average (`agents.weight_average`, which needs members fine-tuned from one parent) it needs nothing shared
but the inputs, and costs one forward pass per member per step. Measured on the stage-1 policies with sampled
actions, both combinations scored under either member (docs/experiments/2026-12-18-efficientnet-stage1.md,
section 17): a tool for the question, not a default.

Each member keeps its own decoder state; they read the same step observations (same backbones, same bev map),
so the members must share arch, policy config and backbones. The stop gate and the other detector options of
`agents.config.DecodingOptions` read the goal detector, which comes from the backbones' folder at training
time: the members must hold the same one.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from agents.policy import PolicyConfig
    >>> from agents.registry import make_policy
    >>> config = PolicyConfig(rgb_dim=8, depth_dim=4, rnn_hidden=16)
    >>> ensemble = PolicyEnsemble([make_policy("rnn", config).eval() for _ in range(2)])
    >>> step = TensorDict({"rgb_feat": torch.zeros(2, 8), "depth_feat": torch.zeros(2, 4),
    ...                    "gps": torch.zeros(2, 2), "compass": torch.zeros(2, 1),
    ...                    "prev_action": torch.full((2,), 6), "objectgoal": torch.zeros(2, dtype=torch.long)},
    ...                   batch_size=[2])
    >>> logits, state = ensemble.act(step, ensemble.initial_state(2))
    >>> bool(torch.allclose(logits.softmax(-1).sum(-1), torch.ones(2)))
    True
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from torch import nn

from .policy import NavPolicy

COMBINES = ("mixture", "product")
"""how members' distributions become one: the mean of their probabilities (a mixture: with sampled actions that
is a member chosen at random per step) or of their log-probabilities, renormalised (a product of experts: an
action, a `stop` above all, needs every member to give it weight)"""


class EnsembleError(ValueError):
    """Members that cannot act as one policy (fewer than two, another arch, config, backbones or detector)."""


def _detector_state(policy: NavPolicy) -> dict[str, torch.Tensor] | None:
    detector = getattr(policy.encoder, "goal_detector", None)
    return None if detector is None else detector.state_dict()


class PolicyEnsemble(nn.Module):
    """Members' distributions combined at every step (`combine`, one of `COMBINES`); `act` returns normalised
    log-probabilities, so that `softmax(logits)` is the combination and every decoding option applies unchanged.

    `encoder`, `decoder`, `config`, `arch` and `backbones_id` are the first member's: the rollout reads them
    for its checks (input sizes, `max_len`, the goal detector), which are the same for every member."""

    def __init__(self, members: Sequence[NavPolicy], labels: Sequence[str] | None = None,
                 combine: str = "mixture"):
        super().__init__()
        if combine not in COMBINES:
            raise EnsembleError(f"combine must be one of {', '.join(COMBINES)}, got {combine!r}")
        self.combine = combine
        members = list(members)
        if len(members) < 2:
            raise EnsembleError(f"an ensemble needs at least two policies, got {len(members)}")
        names = list(labels) if labels is not None else [f"member {i}" for i in range(len(members))]
        first = members[0]
        theirs = _detector_state(first)
        for name, member in zip(names[1:], members[1:], strict=True):
            if member.arch != first.arch:
                raise EnsembleError(f"{name} is arch {member.arch!r}, {names[0]} is {first.arch!r}: "
                                    f"members must share the arch")
            if member.config != first.config:
                differ = sorted(k for k, v in member.config.to_dict().items() if first.config.to_dict()[k] != v)
                raise EnsembleError(f"{name} has another policy config than {names[0]} ({', '.join(differ)}): "
                                    f"members must read the same inputs")
            if getattr(member, "backbones_id", None) != getattr(first, "backbones_id", None):
                raise EnsembleError(f"{name} was trained on backbones {getattr(member, 'backbones_id', None)}, "
                                    f"{names[0]} on {getattr(first, 'backbones_id', None)}")
            mine = _detector_state(member)
            if (mine is None) != (theirs is None) or (mine is not None and any(
                    not torch.equal(mine[k], theirs[k]) for k in theirs)):
                raise EnsembleError(f"{name} holds another goal detector than {names[0]}: the stop gate reads "
                                    f"one detector")
        self.members = nn.ModuleList(members)
        self.member_labels = names
        self.arch = first.arch
        self.config = first.config
        self.backbones_id = getattr(first, "backbones_id", None)
        self.label = f"ensemble of {len(members)} {first.arch}" + (" (product)" if combine == "product" else "")

    @property
    def encoder(self) -> nn.Module:
        return self.members[0].encoder

    @property
    def decoder(self) -> nn.Module:
        return self.members[0].decoder

    def initial_state(self, batch_size: int) -> list[object]:
        return [member.initial_state(batch_size) for member in self.members]

    def act(self, step_obs: Mapping[str, torch.Tensor], state: list[object]) -> tuple[torch.Tensor, list[object]]:
        """log(mean_i softmax(logits_i)) [B, NUM_ACTIONS] (the mixture; the product: mean_i log_softmax(logits_i),
        renormalised) and each member's next state."""
        log_probs, states = [], []
        for member, member_state in zip(self.members, state, strict=True):
            logits, next_state = member.act(step_obs, member_state)
            log_probs.append(torch.log_softmax(logits.float(), dim=-1))
            states.append(next_state)
        stacked = torch.stack(log_probs)
        if self.combine == "product":
            return torch.log_softmax(stacked.mean(dim=0), dim=-1), states
        return torch.logsumexp(stacked, dim=0) - math.log(len(log_probs)), states


def load_ensemble(paths: Sequence[str | Path], arch: str | None = None, combine: str = "mixture") -> PolicyEnsemble:
    """The checkpoints at `paths` (two or more, each checked against `arch` when given) as one policy."""
    from .bc import load_policy

    if len(paths) < 2:
        raise EnsembleError(f"an ensemble needs at least two checkpoints, got {len(paths)}")
    return PolicyEnsemble([load_policy(p, arch) for p in paths], labels=[str(p) for p in paths], combine=combine)

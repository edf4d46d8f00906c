"""Behaviour cloning: the inflection-weighted loss, the optimiser and schedule of the paper, the training
loop the continual strategies hook into, and policy checkpoints.

Loss (paper eq. for L_curr and L_FR): per trajectory, (1/L) sum_t -w_t log pi(a_t | h_1..t) with
w_t = 1 + gamma * 1[a_t != a_{t-1}] (gamma = 3.48, w at the first step = 1), L the number of valid steps;
the batch loss is the mean over trajectories with at least one valid step. a_{t-1} is the previous entry of
the same row, so replayed keyframe sequences are weighted by their own transitions.

Optimisation (paper Sec. 5.1 and appendix A): AdamW, linear warm-up over 1,000 steps to lr (3e-4; LLM 1e-4
with weight decay 0.1), then linear decay to 0 at the last step. Runs shorter than 10,000 steps warm up over
their first 10 % instead (a 300-step test run would otherwise never reach lr).
"""

from __future__ import annotations

import collections
import copy
import math
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path

import torch
import torch.nn.functional as F
from tqdm import tqdm

from cnav_sapien.constants import NUM_ACTIONS

from .files import atomic_torch_save, state_dict_digest
from .hyperparams import PAPER
from .policy import NavPolicy, PolicyConfig
from .registry import check_arch, make_policy

CHECKPOINT_FORMAT = "cnav-policy/1"
FINAL_MEAN_SHARE = 0.05
"""`train_bc`'s "final_mean": the mean over this share of the last steps (at least one)"""
BAR_SMOOTHING = 0.98
"""the progress bar's loss: an exponential running mean with this weight on the past"""
ExtraLoss = Callable[[NavPolicy, Mapping[str, torch.Tensor], dict], tuple[torch.Tensor, dict[str, float]]]


class PolicyCheckpointError(ValueError):
    """A policy checkpoint that is unreadable, corrupt, or of another architecture."""


def inflection_weights(actions: torch.Tensor, mask: torch.Tensor, gamma: float = PAPER.inflection_gamma
                       ) -> torch.Tensor:
    """w [B, T]: 1 + gamma where a_t != a_{t-1} (t >= 1), 1 elsewhere, 0 on invalid steps."""
    changed = torch.zeros_like(actions, dtype=torch.bool)
    changed[:, 1:] = actions[:, 1:] != actions[:, :-1]
    return (1.0 + gamma * changed.float()) * mask.float()


def bc_loss(logits: torch.Tensor, actions: torch.Tensor, mask: torch.Tensor,
            gamma: float = PAPER.inflection_gamma) -> torch.Tensor:
    """Inflection-weighted cross-entropy of logits [B, T, A] against actions [B, T] on valid steps."""
    mask = mask.bool()
    weights = inflection_weights(actions, mask, gamma)
    targets = actions.clamp(0, NUM_ACTIONS - 1).flatten().long()  # padding may hold any value
    nll = F.cross_entropy(logits.float().flatten(0, 1), targets, reduction="none")
    per_step = nll.view_as(weights) * weights
    lengths = mask.sum(1)
    rows = lengths > 0
    if not rows.any():
        return logits.sum() * 0.0
    return (per_step.sum(1)[rows] / lengths[rows]).mean()


def teacher_forced_metrics(policy: NavPolicy, batches: Iterable[Mapping[str, torch.Tensor]]) -> dict[str, float]:
    """How well `policy` fits demonstrations when fed *their* observations (no closed loop): per-step
    accuracy of the argmax against the demonstrated action, the same on inflection steps (a_t != a_{t-1}),
    the BC loss, the share of trajectories whose final `stop` is predicted, and the share with a premature
    `stop` (argmax `stop` at any earlier step, where the closed-loop policy would end the episode).

    Why: set against the closed-loop SR on the same training episodes, it tells compounding errors (the
    policy leaves the demonstrated states) from not fitting the demonstrations at all.
    """
    from cnav_sapien.constants import STOP

    was = policy.training
    policy.eval()
    steps = correct = inflections = inflection_correct = rows = final_stop = premature = 0
    loss_sum = 0.0
    with torch.no_grad():
        for batch in batches:
            logits = policy(batch)["logits"]
            mask, actions = batch["mask"].bool(), batch["action"].long()
            pred = logits.argmax(-1)
            hit = (pred == actions) & mask
            turn = inflection_weights(actions, mask, gamma=1.0) > 1.0  # the BC loss's inflection steps
            lengths = mask.sum(1)
            valid = lengths > 0
            last = (lengths - 1).clamp(min=0)
            is_stop = pred == STOP
            before = torch.arange(mask.shape[1]).unsqueeze(0) < last.unsqueeze(1)
            steps += int(mask.sum())
            correct += int(hit.sum())
            inflections += int(turn.sum())
            inflection_correct += int((hit & turn).sum())
            rows += int(valid.sum())
            final_stop += int(is_stop.gather(1, last.unsqueeze(1)).squeeze(1)[valid].sum())
            premature += int((is_stop & before).any(1)[valid].sum())  # before the last valid step
            loss_sum += float(bc_loss(logits, actions, mask)) * int(valid.sum())
    policy.train(was)
    return {"trajectories": rows, "steps": steps, "accuracy": correct / max(1, steps),
            "inflection_accuracy": inflection_correct / max(1, inflections), "bc_loss": loss_sum / max(1, rows),
            "final_stop_predicted": final_stop / max(1, rows), "premature_stop": premature / max(1, rows)}


def progress_targets(mask: torch.Tensor, horizon: float) -> torch.Tensor:
    """Goal proximity [B, T] of whole (right-padded) trajectories: exp(-(steps left until the final `stop`) /
    horizon), 1 at the stop frame; 0 on padding. Rows must end at their trajectory's stop (as
    `agents.batches.TrajectoryBatches` gives them: a random start crops the front only)."""
    mask = mask.bool()
    lengths = mask.sum(1, keepdim=True)
    t = torch.arange(mask.shape[1], device=mask.device).unsqueeze(0)
    steps_left = (lengths - 1 - t).clamp(min=0).float()
    return torch.exp(-steps_left / horizon) * mask.float()


def progress_loss(progress_logit: torch.Tensor, mask: torch.Tensor, horizon: float) -> torch.Tensor:
    """Binary cross-entropy of the proximity head against `progress_targets`, averaged over valid steps."""
    mask = mask.bool()
    if not mask.any():
        return progress_logit.sum() * 0.0
    targets = progress_targets(mask, horizon)
    bce = F.binary_cross_entropy_with_logits(progress_logit.float(), targets, reduction="none")
    return bce[mask].mean()


def make_optimizer(policy: NavPolicy, *, lr: float | None = None, weight_decay: float | None = None
                   ) -> torch.optim.AdamW:
    """AdamW over the trainable parameters; defaults: the paper's lr (LLM: 1e-4, weight decay 0.1)."""
    llm = policy.arch == "llm"
    lr = lr if lr is not None else (PAPER.lr_llm if llm else PAPER.lr)
    if weight_decay is None:
        weight_decay = PAPER.weight_decay_llm if llm else 0.01
    params = [p for p in policy.parameters() if p.requires_grad]
    return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)


def warmup_steps_for(total_steps: int, warmup_steps: int = PAPER.warmup_steps) -> int:
    return min(warmup_steps, max(1, total_steps // 10))


def warmup_linear_decay(optimizer: torch.optim.Optimizer, total_steps: int, warmup_steps: int | None = None
                        ) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up to the optimiser's lr over `warmup_steps` (default `warmup_steps_for(total_steps)`),
    then linear decay to 0 at `total_steps`."""
    warmup = warmup_steps_for(total_steps) if warmup_steps is None else max(1, warmup_steps)

    def factor(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        return max(0.0, (total_steps - step) / max(1, total_steps - warmup))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


def _to_device(batch: Mapping[str, torch.Tensor], device: torch.device) -> Mapping[str, torch.Tensor]:
    if hasattr(batch, "to"):
        return batch.to(device)
    return {k: v.to(device) for k, v in batch.items()}


def _batches(dataloader_fn: Callable[[], Iterable], steps: int):
    done = 0
    while done < steps:
        empty = True
        for batch in dataloader_fn():
            empty = False
            yield batch
            done += 1
            if done >= steps:
                return
        if empty:
            raise ValueError("dataloader_fn() yielded no batch")


def train_bc(
    policy: NavPolicy, dataloader_fn: Callable[[], Iterable[Mapping[str, torch.Tensor]]], *,
    steps: int | None = None, epochs: int | None = None, lr: float | None = None,
    weight_decay: float | None = None, warmup_steps: int | None = None, grad_clip: float | None = 1.0,
    gamma: float = PAPER.inflection_gamma, extra_loss: ExtraLoss | None = None,
    device: str | torch.device | None = None, progress: bool = True, log_every: int = 10,
    on_log: Callable[[dict[str, float]], None] | None = None,
    validate: Callable[[NavPolicy], float] | None = None, validate_every: int = 0,
) -> dict:
    """Behaviour-clone `policy` on batches from `dataloader_fn()` (called again for every epoch).

    Give `steps`, or `epochs` with a sized iterable. `extra_loss(policy, batch, out)` -> (loss, logs) is
    added to the BC loss (`out` is `policy(batch)`: features and logits), and so is `config.progress_loss` times
    `progress_loss` where the policy has a proximity head; continual strategies put their
    distillation / replay terms there. Every `log_every` steps `on_log` receives the running logs.

    `validate(policy) -> loss` (e.g. the teacher-forced BC loss on held-out houses) runs every `validate_every`
    steps and after the last; the weights with the lowest value are restored at the end. Why: on a few
    hundred demonstrations the training loss keeps falling while the policy memorises its houses; a held-out
    loss turns up when that starts.
    Returns {"steps", "seconds", "steps_per_second", "final": last logs, "final_mean": the mean BC loss and
    loss over the last `FINAL_MEAN_SHARE` of the steps, "history": [logs ...]} and, with `validate`,
    "validation": [{"step", "val_loss"} ...] and "best_step". The bar shows a running mean (`BAR_SMOOTHING`).
    Why both: one batch's loss swings with its trajectories' lengths (length buckets), so a last-batch number
    says little about how far training fitted its data.
    """
    if steps is None:
        if epochs is None:
            raise ValueError("train_bc needs steps or epochs")
        steps = epochs * len(dataloader_fn())
    device = torch.device(device) if device is not None else next(policy.parameters()).device
    policy.to(device).train()
    optimizer = make_optimizer(policy, lr=lr, weight_decay=weight_decay)
    scheduler = warmup_linear_decay(optimizer, steps, warmup_steps)
    params = [p for group in optimizer.param_groups for p in group["params"]]
    history: list[dict[str, float]] = []
    logs: dict[str, float] = {}
    start = time.perf_counter()
    bar = tqdm(total=steps, desc=f"bc {policy.arch}", disable=not progress)
    validation: list[dict[str, float]] = []
    best: tuple[float, int, dict] | None = None
    tail = max(1, math.ceil(steps * FINAL_MEAN_SHARE))
    last_losses: collections.deque = collections.deque(maxlen=tail)
    running: float | None = None
    for step, batch in enumerate(_batches(dataloader_fn, steps), start=1):
        batch = _to_device(batch, device)
        out = policy(batch)
        loss = bc_loss(out["logits"], batch["action"], batch["mask"], gamma)
        logs = {"bc_loss": loss.item()}
        if "progress_logit" in out:
            aux = progress_loss(out["progress_logit"], batch["mask"], policy.config.progress_horizon)
            loss = loss + policy.config.progress_loss * aux
            logs["progress_loss"] = aux.item()
        if extra_loss is not None:
            extra, extra_logs = extra_loss(policy, batch, out)
            loss = loss + extra
            logs.update(extra_logs)
        logs["loss"] = loss.item()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(params, grad_clip)
        optimizer.step()
        scheduler.step()
        logs["lr"] = scheduler.get_last_lr()[0]
        last_losses.append((logs["bc_loss"], logs["loss"]))
        running = logs["loss"] if running is None else BAR_SMOOTHING * running + (1 - BAR_SMOOTHING) * logs["loss"]
        bar.update(1)
        if step % log_every == 0 or step == steps:
            bar.set_postfix(loss=f"{running:.3f}")
            history.append({"step": step, **logs})
            if on_log is not None:
                on_log(history[-1])
        if validate is not None and ((validate_every and step % validate_every == 0) or step == steps):
            val_loss = float(validate(policy))
            policy.train()
            validation.append({"step": step, "val_loss": val_loss})
            bar.set_postfix(loss=f"{running:.3f}", val=f"{val_loss:.3f}")
            if best is None or val_loss < best[0]:
                best = (val_loss, step, copy.deepcopy(policy.state_dict()))
    bar.close()
    seconds = time.perf_counter() - start
    out = {"steps": steps, "seconds": seconds, "steps_per_second": steps / max(seconds, 1e-9), "final": logs,
           "final_mean": {"bc_loss": sum(b for b, _ in last_losses) / len(last_losses),
                          "loss": sum(t for _, t in last_losses) / len(last_losses), "steps": len(last_losses)},
           "history": history}
    if best is not None:
        policy.load_state_dict(best[2])
        out.update(validation=validation, best_step=best[1], best_val_loss=best[0])
    return out


BACKBONES_KEY = "backbones"  # checkpoint `extra` key: the backbone_id the policy was trained on

def save_policy(path: str | Path, policy: NavPolicy, config: PolicyConfig | None = None, *,
                extra: dict | None = None, backbones_id: str | None = None) -> Path:
    """Write arch, config, weights and their sha256 atomically to `path`.

    `config` is the PolicyConfig the policy was built with (default: `policy.config`); a different one is
    refused, so that `load_policy` rebuilds exactly this model. `extra` (JSON-like) is stored alongside.
    `backbones_id` (`agents.feature_cache.backbone_id` of the frozen backbones it was trained on; default: the
    policy's own `backbones_id` when it was loaded from a checkpoint) is stored in `extra["backbones"]`, so
    evaluation refuses other backbones of the same sizes instead of silently feeding it foreign features.
    """
    config = config or policy.config
    if config != policy.config:
        raise PolicyCheckpointError(f"save_policy: config {config} is not the policy's own config {policy.config}")
    backbones_id = backbones_id or getattr(policy, "backbones_id", None)
    extra = {**(extra or {}), **({BACKBONES_KEY: backbones_id} if backbones_id else {})}
    state = {k: v.detach().cpu() for k, v in policy.state_dict().items()}
    payload = {"format": CHECKPOINT_FORMAT, "arch": policy.arch, "config": config.to_dict(), "state_dict": state,
               "sha256": state_dict_digest(state), "extra": extra}
    atomic_torch_save(payload, path)
    return Path(path)


def read_checkpoint(path: str | Path) -> dict:
    """The verified checkpoint dict (format, arch, config, state_dict, sha256, extra)."""
    path = Path(path)
    if not path.is_file():
        raise PolicyCheckpointError(f"policy checkpoint {path} not found")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unpickling failure means the file is unusable
        raise PolicyCheckpointError(f"policy checkpoint {path} is unreadable ({type(e).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise PolicyCheckpointError(f"policy checkpoint {path} is not a {CHECKPOINT_FORMAT} file")
    digest = state_dict_digest(payload["state_dict"])
    if digest != payload["sha256"]:
        raise PolicyCheckpointError(f"policy checkpoint {path} is corrupt (weights sha256 {digest[:12]}... "
                                    f"!= recorded {payload['sha256'][:12]}...)")
    return payload


def load_policy(path: str | Path, arch: str | None = None, *, map_location: str | torch.device = "cpu"
                ) -> NavPolicy:
    """Rebuild the checkpoint's policy and load its weights; with `arch`, refuse a checkpoint of another arch.
    The policy's `backbones_id` is the id of the backbones it was trained on (None in checkpoints written
    before it was recorded)."""
    payload = read_checkpoint(path)
    stored = payload["arch"]
    if arch is not None and check_arch(arch) != stored:
        raise PolicyCheckpointError(f"policy checkpoint {path} holds arch {stored!r}, not {arch!r}")
    policy = make_policy(stored, PolicyConfig.from_dict(payload["config"]))
    try:
        policy.load_state_dict(payload["state_dict"])
    except RuntimeError as e:
        first = str(e).strip().splitlines()[0]
        raise PolicyCheckpointError(f"policy checkpoint {path} does not fit its own arch {stored!r}: {first}"
                                    ) from None
    policy.backbones_id = payload["extra"].get(BACKBONES_KEY)
    return policy.to(map_location)

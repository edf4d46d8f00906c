"""The worker pool: policies and backbones as picklable specs, groups of episodes taken by spawned processes (one
torch thread each) from a shared queue as each finishes its last one, records and recorded trajectories sent
back through a queue.

Why a queue and not blocks dealt up front: a group's length is unknown until it is played (a time-out is 500
steps, a quick success 30), so fixed blocks left one worker idle for minutes at the end of an evaluation (17 %
of the worker-seconds of a 75-episode run). Results do not depend on which worker plays a group: every group
starts from a fresh policy state with per-episode seeds."""

from __future__ import annotations

import os
import queue as queue_lib
import traceback
from collections.abc import Mapping
from typing import Any

import torch
from tensordict import TensorDict

from .records import EpisodeRecord
from .rollout import EpisodeRunner, RolloutPolicy, add_timing, run_groups


def policy_spec(policy: RolloutPolicy) -> dict[str, Any]:
    """A picklable description of `policy` for worker processes: a `NavPolicy` as arch + config + state
    dict, a `PolicyEnsemble` as its members' specs, a baseline as its `spec()`, anything else pickled as it
    is."""
    from agents.ensemble import PolicyEnsemble
    from agents.policy import NavPolicy
    from agents.registry import make_policy

    if isinstance(policy, PolicyEnsemble):
        return {"kind": "ensemble", "labels": list(policy.member_labels), "combine": policy.combine,
                "members": [policy_spec(member) for member in policy.members]}
    if isinstance(policy, NavPolicy):
        state = {k: v.detach().cpu() for k, v in policy.state_dict().items()}
        if set(make_policy(policy.arch, policy.config).state_dict()) == set(state):
            return {"kind": "nav", "arch": policy.arch, "config": policy.config.to_dict(), "state_dict": state,
                    "backbones_id": getattr(policy, "backbones_id", None)}
    if hasattr(policy, "spec"):
        return {"kind": "baseline", **policy.spec()}
    return {"kind": "object", "policy": policy}


def build_policy(spec: Mapping[str, Any]) -> RolloutPolicy:
    """The policy `policy_spec` described, in eval mode."""
    if spec["kind"] == "nav":
        from agents.policy import PolicyConfig
        from agents.registry import make_policy

        policy = make_policy(spec["arch"], PolicyConfig.from_dict(spec["config"]))
        policy.load_state_dict(spec["state_dict"])
        policy.backbones_id = spec.get("backbones_id")
        return policy.eval()
    if spec["kind"] == "ensemble":
        from agents.ensemble import PolicyEnsemble

        return PolicyEnsemble([build_policy(m) for m in spec["members"]], labels=spec["labels"],
                              combine=spec["combine"]).eval()
    if spec["kind"] == "baseline":
        from agents.baselines import make_baseline

        return make_baseline(spec["name"], **spec.get("kwargs", {}))
    return spec["policy"]


def backbones_spec(backbones) -> dict[str, Any] | None:
    """Small backbones as config + state dict; others (open_clip) pickled as they are."""
    if backbones is None:
        return None
    if getattr(backbones, "kind", None) == "small":
        return {"kind": "small", "config": dict(backbones.config),
                "state_dict": {k: v.detach().cpu() for k, v in backbones.state_dict().items()}}
    return {"kind": "object", "backbones": backbones}


def build_backbones(spec: Mapping[str, Any] | None):
    if spec is None:
        return None
    if spec["kind"] == "small":
        from agents.backbones import SmallBackboneConfig, small_backbones

        backbones = small_backbones(SmallBackboneConfig.from_dict(spec["config"]))
        backbones.load_state_dict(spec["state_dict"])
        return backbones.eval().requires_grad_(False)
    return spec["backbones"]


def _worker(rank: int, task: dict[str, Any], todo, results) -> None:
    os.environ["LP_NUM_THREADS"] = "1"
    torch.set_num_threads(1)
    runner = None
    try:
        policy = build_policy(task["policy"])
        backbones = build_backbones(task["backbones"])
        runner = EpisodeRunner(policy, backbones, **task["runner"])
        # trajectories travel as numpy arrays (pickled through the pipe, no shared-memory file handles)
        run_groups(runner, iter(todo.get, None), task["groups"], task["episodes"], task["seeds"],
                    lambda i, record, traj: results.put(("episode", rank, i, (record.to_json(), None if traj is None
                                                         else {k: v.numpy() for k, v in traj.items()}))))
        results.put(("done", rank, None, dict(runner.timing)))
    except BaseException as e:  # noqa: BLE001 - reported to the parent, which raises
        results.put(("error", rank, None, f"{type(e).__name__}: {e}\n{traceback.format_exc()}"))
    finally:
        if runner is not None:
            runner.close()


def run_workers(workers: int, groups: list[list[int]], task: dict[str, Any], bar
                ) -> tuple[dict[int, EpisodeRecord], dict[int, TensorDict], dict[str, float]]:
    """Play `groups` on `workers` spawned processes: records and trajectories by episode index, and the
    workers' `EpisodeRunner.timing` summed (worker-seconds)."""
    import torch.multiprocessing as mp

    ctx = mp.get_context("spawn")
    results, todo = ctx.Queue(), ctx.Queue()
    n_procs = min(workers, len(groups))
    for g in range(len(groups)):
        todo.put(g)
    for _ in range(n_procs):
        todo.put(None)  # one "no more groups" per worker
    procs = []
    for rank in range(n_procs):
        p = ctx.Process(target=_worker, args=(rank, {**task, "groups": groups}, todo, results), daemon=True)
        p.start()
        procs.append(p)
    records: dict[int, EpisodeRecord] = {}
    trajectories: dict[int, TensorDict] = {}
    timing: dict[str, float] = {}
    done: set[int] = set()
    try:
        while len(done) < len(procs):
            try:
                kind, rank, index, payload = results.get(timeout=2.0)
            except queue_lib.Empty:
                dead = [r for r, p in enumerate(procs) if r not in done and not p.is_alive()]
                if dead:
                    raise RuntimeError(f"evaluation worker {dead[0]} exited with code {procs[dead[0]].exitcode}"
                                       ) from None
                continue
            if kind == "episode":
                record, traj = payload
                records[index] = EpisodeRecord(**record)
                if traj is not None:
                    trajectories[index] = TensorDict({k: torch.from_numpy(v) for k, v in traj.items()},
                                                     batch_size=[record["steps"]])
                bar.update(1)
            elif kind == "done":
                done.add(rank)
                add_timing(timing, payload)
            else:
                raise RuntimeError(f"evaluation worker {rank} failed: {payload}")
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
            p.join(timeout=10)
    return records, trajectories, timing

"""The rollout engine: `EpisodeRunner` plays groups of episodes in lockstep on the envs of one process (one
batched `encode_frames` and one batched `act` per step), and the checks a policy and the decoding options
must pass before a rollout."""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Protocol

import torch
from tensordict import TensorDict

from agents.config import DecodingOptions
from cnav_sapien.constants import ENV_ID, MOVE_FORWARD, NAV, NUM_ACTIONS, STOP
from cnav_sapien.episodes import Episode

from .pictures import draw_episode_topdown, video_frame, write_video
from .records import EpisodeRecord, EvaluationError

DECODINGS = ("greedy", "sample")  # how an action is chosen from the policy's logits
TIMING_PHASES = ("reset", "encode", "bev_map", "policy", "env_step", "pictures")
"""where `EpisodeRunner.timing` puts a rollout's seconds: env resets (house rebuilds included), the frozen
backbones, the bev map, the policy (act, goal detector, decoding), env steps (simulation, render, expert),
videos / pictures; `other` (Python between them) is the rest of the wall time of `run_group`"""
# `stop_approach`'s forward steps per episode at most: 3 m, the far end of the goal detector's distance at the
# false stops it is for; an approach that cannot succeed (a false detection, a wall in the way) costs an
# episode at most these steps before it stops
APPROACH_STEPS = round(3.0 / NAV.forward_step_m)


class RolloutPolicy(Protocol):
    """What `evaluate_policy` needs: `NavPolicy` and the baselines of `agents.baselines` have it.

    Optional attributes: `needs_features` (False: skip the backbones), `needs_expert` (True: the env adds
    the shortest-path expert's action to the observations as `expert_action`), `arch` (a name; "bev" gets
    a `bev_map`), `spec()` (a picklable description for worker processes).
    """

    def initial_state(self, batch_size: int) -> object: ...

    def act(self, step_obs: Mapping[str, torch.Tensor], state: object) -> tuple[torch.Tensor, object]: ...


class StepLabels(Protocol):
    """What a rollout that records labelled steps needs (`agents.dagger.OnPolicyLabels` has it): the action
    the env executes, given the policy's and the expert's."""

    def executed(self, episode_seed: int, step: int, policy_action: int, expert_action: int) -> int: ...


def policy_name(policy: RolloutPolicy) -> str:
    return str(getattr(policy, "label", None) or getattr(policy, "arch", None) or type(policy).__name__)


def check_decoding(options: DecodingOptions) -> None:
    """One-line refusal of an unknown decoding, a temperature that is not a positive finite number, a stop
    threshold or stop gate outside [0, 1), a stop distance, approach or walk distance that is not a finite
    number >= 0, or more than one of them (each decides what a stop with the goal out of reach does)."""
    o = options
    if o.decoding not in DECODINGS:
        raise EvaluationError(f"decoding must be one of {', '.join(DECODINGS)}, got {o.decoding!r}")
    if not (math.isfinite(float(o.temperature)) and float(o.temperature) > 0):
        raise EvaluationError(f"temperature must be > 0, got {o.temperature}")
    if not 0.0 <= float(o.stop_threshold) < 1.0:
        raise EvaluationError(f"stop threshold must be in [0, 1), got {o.stop_threshold}")
    if not 0.0 <= float(o.stop_gate) < 1.0:
        raise EvaluationError(f"stop gate must be in [0, 1), got {o.stop_gate}")
    if not (math.isfinite(float(o.stop_distance)) and float(o.stop_distance) >= 0):
        raise EvaluationError(f"stop distance must be a number of metres >= 0, got {o.stop_distance}")
    if not (math.isfinite(float(o.stop_approach)) and float(o.stop_approach) >= 0):
        raise EvaluationError(f"stop approach must be a number of metres >= 0, got {o.stop_approach}")
    if not (math.isfinite(float(o.stop_walk)) and float(o.stop_walk) >= 0):
        raise EvaluationError(f"stop walk must be a number of metres >= 0, got {o.stop_walk}")
    if sum(float(v) > 0 for v in (o.stop_distance, o.stop_approach, o.stop_walk)) > 1:
        raise EvaluationError("choose one of stop distance, stop approach and stop walk (each decides what a "
                              "stop with the goal out of reach does)")


def check_stop_gate(policy: RolloutPolicy, options: DecodingOptions) -> None:
    """A stop gate (on p(visible) or on distance) or a stop approach needs the policy's goal detector (goal
    cues); one line for a policy without one."""
    detector = getattr(getattr(policy, "encoder", None), "goal_detector", None)
    if options.uses_detector and detector is None:
        raise EvaluationError(f"a stop gate needs a policy with goal cues (its goal detector decides); "
                              f"{policy_name(policy)} has none")


def check_compatible(policy: RolloutPolicy, backbones, max_steps: int) -> None:
    if not getattr(policy, "needs_features", True):
        return
    if backbones is None:
        raise EvaluationError(f"policy {policy_name(policy)!r} needs frozen backbones (got None)")
    config = getattr(policy, "config", None)
    for key, got in (("rgb_dim", backbones.rgb_dim), ("depth_dim", backbones.depth_dim)):
        want = getattr(config, key, got)
        if want != got:
            raise EvaluationError(f"policy expects {key} {want}, but the backbones give {got}")
    trained_on = getattr(policy, "backbones_id", None)
    if trained_on is not None:
        from agents.feature_cache import backbone_id

        if backbone_id(backbones) != trained_on:
            raise EvaluationError(f"policy was trained on backbones {trained_on}, not on these "
                                  f"({backbone_id(backbones)}); pass the --backbones it was trained with")
    max_len = getattr(getattr(policy, "decoder", None), "max_len", None)
    if max_len is not None and max_steps > max_len:
        raise EvaluationError(f"max_steps {max_steps} exceeds the decoder's max_len {max_len}")


class EpisodeRunner:
    """Runs groups of episodes in lockstep on `batch_envs` envs of one process (see `agents.evaluation`)."""

    def __init__(self, policy: RolloutPolicy, backbones, *, episodes_path: str, image_size: int, preset: str,
                 split: str, library: str | None, batch_envs: int, max_steps: int,
                 video_dir: str | None = None, topdown_dir: str | None = None, house_range: str = "eval",
                 decoding_options: DecodingOptions | None = None, labels: StepLabels | None = None,
                 expert: str = "shortest", recolor_objects: float = 0.0):
        import gymnasium as gym

        import cnav_sapien  # noqa: F401  (registers the env)

        self.policy = policy
        self.backbones = backbones
        self.max_steps = max_steps
        self.decoding = decoding_options or DecodingOptions()
        check_decoding(self.decoding)
        self.needs_features = getattr(policy, "needs_features", True)
        self.needs_depth = getattr(policy, "needs_depth", False)  # map agents: raw depth, tilt, active rows
        self.labels = labels
        self.needs_expert = getattr(policy, "needs_expert", False) or labels is not None
        self.bev = getattr(policy, "arch", None) == "bev"
        encoder = getattr(policy, "encoder", None)
        self.detector = getattr(encoder, "goal_detector", None)  # goal-cue policies: recorded per episode
        check_stop_gate(policy, self.decoding)
        self.trajectories: list[TensorDict] = []  # with `labels`: those of the last group, in its order
        self.video_dir = Path(video_dir) if video_dir else None
        self.topdown_dir = Path(topdown_dir) if topdown_dir else None
        params = list(policy.parameters()) if hasattr(policy, "parameters") else []
        self.device = params[0].device if params else torch.device("cpu")
        self.timing: dict[str, float] = defaultdict(float)  # seconds per TIMING_PHASES entry + "other", "total"
        self.envs = [gym.make(ENV_ID, split=split, preset=preset, house_range=house_range, episodes_path=episodes_path,
                              image_size=image_size, library=library, expert_observation=self.needs_expert,
                              expert=expert, max_episode_steps=max_steps, recolor_objects=recolor_objects)
                     for _ in range(batch_envs)]

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def _features(self, obs: list[dict], rows: list[int], last: dict[str, torch.Tensor] | None
                  ) -> tuple[torch.Tensor, torch.Tensor]:
        n = len(obs)
        if not self.needs_features:
            return torch.zeros(n, 0), torch.zeros(n, 0)
        rgb = torch.cat([obs[k]["rgb"] for k in rows])
        depth = torch.cat([obs[k]["depth"] for k in rows])
        t0 = time.perf_counter()
        rgb_feat, depth_feat = self.backbones.encode_frames(rgb, depth)
        self.timing["encode"] += time.perf_counter() - t0
        if last is None:
            return rgb_feat, depth_feat
        out_rgb, out_depth = last["rgb_feat"].clone(), last["depth_feat"].clone()
        out_rgb[rows], out_depth[rows] = rgb_feat.to(out_rgb.device), depth_feat.to(out_depth.device)
        return out_rgb, out_depth

    def _step_obs(self, obs: list[dict], rows: list[int], last: TensorDict | None, mapper, seeds: torch.Tensor
                  ) -> TensorDict:
        """The policy's inputs for all rows (`rows`: those still playing; finished rows keep their last
        features). Policies with `needs_depth` also get `depth`, `tilt` and `active` (which rows play)."""
        n = len(obs)
        rgb_feat, depth_feat = self._features(obs, rows, last)
        data = {
            "rgb_feat": rgb_feat, "depth_feat": depth_feat,
            "gps": torch.cat([o["gps"] for o in obs]).float(),
            "compass": torch.cat([o["compass"] for o in obs]).float(),
            "prev_action": torch.cat([o["prev_action"] for o in obs]).reshape(n).long(),
            "objectgoal": torch.cat([o["objectgoal"] for o in obs]).reshape(n).long(),
            "episode_seed": seeds,
        }
        if self.needs_expert:
            data["expert_action"] = torch.cat([o["expert_action"] for o in obs]).reshape(n).long()
        if self.needs_depth:
            data["depth"] = torch.cat([o["depth"] for o in obs]).float()
            data["tilt"] = torch.cat([o["tilt"] for o in obs]).reshape(n).float()
            data["active"] = torch.zeros(n, dtype=torch.bool)
            data["active"][rows] = True
        if self.bev:
            t0 = time.perf_counter()
            data["bev_map"] = mapper.step(torch.cat([o["depth"] for o in obs]), data["gps"], data["compass"],
                                          torch.cat([o["tilt"] for o in obs]).reshape(n))
            self.timing["bev_map"] += time.perf_counter() - t0
        return TensorDict(data, batch_size=[n]).to(self.device)

    def _choose(self, logits: torch.Tensor, generators: list[torch.Generator] | None,
                answer: tuple[list[float], list[float]] | None = None) -> tuple[list[int], list[float]]:
        """One action per row: argmax, or a draw of row k by generator k (rows never share randomness); and
        each row's p(stop). Rows whose p(stop) is under `stop_threshold`, whose goal detector's p(visible)
        is under `stop_gate`, or whose detector distance (`answer`: p(visible), metres) is over
        `stop_distance`, choose among the other actions."""
        d = self.decoding
        logits = logits.detach().float().cpu()
        stop_probs = torch.softmax(logits, dim=-1)[:, STOP]
        if d.stop_threshold > 0:
            logits = logits.clone()
            logits[stop_probs < d.stop_threshold, STOP] = -math.inf
        if d.stop_gate > 0 and answer is not None:
            logits = logits.clone()
            logits[torch.tensor(answer[0]) < d.stop_gate, STOP] = -math.inf
        if d.stop_distance > 0 and answer is not None:
            logits = logits.clone()
            logits[torch.tensor(answer[1]) > d.stop_distance, STOP] = -math.inf
        if generators is None:
            return logits.argmax(-1).tolist(), stop_probs.tolist()
        probs = torch.softmax(logits / float(d.temperature), dim=-1)
        return ([int(torch.multinomial(probs[k], 1, generator=g)) for k, g in enumerate(generators)],
                stop_probs.tolist())

    def _approach(self, actions: list[int], answer: tuple[list[float], list[float]] | None, rows: list[int],
                  approached: list[int]) -> None:
        """`stop_approach`, in place: a row that takes stop while its goal detector puts the goal more than
        `stop_approach` metres away starts an approach: from then on it moves forward, whatever the policy
        says, until the detector puts the goal within `stop_approach` or APPROACH_STEPS forward steps are
        spent (`approached` counts them), and then stops. Why: the false stops of goal-cue policies in houses
        of unseen furniture models come with the goal in view but 1-3 m off (docs/experiments/
        2026-12-18-efficientnet-stage1.md, section 13); refusing those stops (`stop_distance`), or stepping
        forward once and handing back, lets the policy turn away instead of walking the rest of the way (both
        measured: false stops became time-outs). An approach ends in a stop, so it never makes a time-out.
        Measured with it (section 15): no outcome changes, since most such stops face an obstacle (the forward
        steps move the agent nowhere); kept, off by default, as the measurement's tool."""
        reach = self.decoding.stop_approach
        if reach <= 0 or answer is None:
            return
        for k in rows:
            far = answer[1][k] > reach
            if approached[k] == 0 and not (actions[k] == STOP and far):
                continue
            if far and approached[k] < APPROACH_STEPS:
                actions[k] = MOVE_FORWARD
                approached[k] += 1
            else:
                actions[k] = STOP

    def _goal_cues(self, last: TensorDict) -> torch.Tensor | None:
        """The detector's cue vector [n, 2 + bands] for each row's goal (p(visible), distance / DISTANCE_SCALE,
        p(band)...), or None without a detector."""
        if self.detector is None:
            return None
        with torch.inference_mode():
            return self.detector.cue_vector(last["rgb_feat"], last["depth_feat"], last["objectgoal"]).float().cpu()

    @staticmethod
    def _goal_answer(cues: torch.Tensor | None) -> tuple[list[float], list[float]] | None:
        """p(visible) and distance (metres) for each row's goal from `_goal_cues`, or None without a detector."""
        if cues is None:
            return None
        from agents.goal_cues import DISTANCE_SCALE

        return cues[:, 0].tolist(), (cues[:, 1] * DISTANCE_SCALE).tolist()

    def _observe_walk(self, walkers: list | None, obs: list[dict], rows: list[int], cues: torch.Tensor | None
                      ) -> None:
        """`stop_walk`: fuse each playing row's frame and goal cue into its walker's map."""
        if walkers is None:
            return
        from agents.frontier import GoalCue

        for k in rows:
            o = obs[k]
            cue = None if cues is None else GoalCue.from_cue_vector(cues[k])
            walkers[k].observe(o["depth"][0].numpy(), o["gps"].reshape(-1)[:2].tolist(),
                               float(o["compass"].reshape(-1)[0]), float(o["tilt"].reshape(-1)[0]), cue)

    @staticmethod
    def _walk(actions: list[int], walkers: list | None, rows: list[int]) -> None:
        """`stop_walk`, in place (after `_observe_walk` of this frame): a row under way on its walk takes the
        walk's action; a row whose decoded action is stop starts one (`agents.stop_walk.StopWalker.on_stop`),
        which says stop where the goal spot is already within reach."""
        if walkers is None:
            return
        for k in rows:
            if walkers[k].walking:
                actions[k] = walkers[k].next_action()
            elif actions[k] == STOP:
                actions[k] = walkers[k].on_stop()

    def _record_step(self, steps: list[dict], last: TensorDict, k: int, obs: dict, t: int, policy_action: int,
                     seed: int) -> int:
        """Keep row k of this step's policy inputs with the expert's action as the label (`action`, the
        feature cache's BC target) and return the action to execute (`StepLabels.executed`)."""
        label = int(last["expert_action"][k])
        row = {key: last[key][k].cpu() for key in ("rgb_feat", "depth_feat", "gps", "compass", "prev_action",
                                                    "objectgoal")}
        row.update(tilt=obs["tilt"].reshape(1).float(), action=torch.tensor(label), step=torch.tensor(t),
                   policy_action=torch.tensor(int(policy_action)))
        if self.bev:
            row["bev_map"] = last["bev_map"][k].cpu().to(torch.float16)
        steps.append(row)
        return self.labels.executed(seed, t, int(policy_action), label)

    def run_group(self, indices: Sequence[int], episodes: Sequence[Episode], seeds: Sequence[int]
                  ) -> list[EpisodeRecord]:
        """Play episodes `indices` (positions in the env's episode file) together; one record each (and,
        with `labels`, one trajectory each in `self.trajectories`)."""
        from agents.bev_map import BevMapper

        start = time.perf_counter()
        timed = {k: self.timing[k] for k in TIMING_PHASES}
        self.trajectories = []
        n = len(indices)
        envs = self.envs[:n]
        obs = [env.reset(options={"episode_index": int(i)})[0] for env, i in zip(envs, indices, strict=True)]
        self.timing["reset"] += time.perf_counter() - start
        seeds_t = torch.tensor([s & 0x7FFF_FFFF_FFFF_FFFF for s in seeds], dtype=torch.int64)
        mapper = BevMapper(n) if self.bev else None
        sample = self.decoding.decoding == "sample"
        generators = [torch.Generator().manual_seed(int(s)) for s in seeds_t] if sample else None
        state = self.policy.initial_state(n)
        active = [True] * n
        steps = [0] * n
        stop_probs = [0.0] * n
        goal_seen: list[tuple[float, float] | None] = [None] * n
        approached = [0] * n
        walkers = None
        if self.decoding.stop_walk > 0:
            from agents.stop_walk import StopWalker

            walkers = [StopWalker(float(self.decoding.stop_walk)) for _ in range(n)]
        infos: list[dict | None] = [None] * n
        poses = [[env.unwrapped.agent_pose[:2]] for env in envs]
        frames = [[video_frame(o["rgb"][0].numpy(), o["depth"][0].numpy())] for o in obs] if self.video_dir else None
        recorded: list[list[dict]] | None = [[] for _ in range(n)] if self.labels is not None else None
        last = None
        while any(active):
            rows = [k for k in range(n) if active[k]]
            last = self._step_obs(obs, rows, last, mapper, seeds_t)
            t0 = time.perf_counter()
            with torch.inference_mode():
                logits, state = self.policy.act(last, state)
            if logits.shape != (n, NUM_ACTIONS):
                raise EvaluationError(f"policy.act returned logits of shape {tuple(logits.shape)}, "
                                      f"expected {(n, NUM_ACTIONS)}")
            cues = self._goal_cues(last)
            answer = self._goal_answer(cues)
            actions, p_stop = self._choose(logits, generators, answer)
            self._approach(actions, answer, rows, approached)
            self._observe_walk(walkers, obs, rows, cues)
            self._walk(actions, walkers, rows)
            self.timing["policy"] += time.perf_counter() - t0
            if recorded is not None:
                for k in rows:
                    actions[k] = self._record_step(recorded[k], last, k, obs[k], steps[k], actions[k], seeds[k])
            for k in rows:
                t0 = time.perf_counter()
                obs[k], _, terminated, truncated, info = envs[k].step(int(actions[k]))
                if walkers is not None:
                    walkers[k].end_step(int(actions[k]))
                self.timing["env_step"] += time.perf_counter() - t0
                steps[k] += 1
                stop_probs[k] = p_stop[k]
                if answer is not None:
                    goal_seen[k] = (answer[0][k], answer[1][k])
                poses[k].append(envs[k].unwrapped.agent_pose[:2])
                if frames is not None:
                    frames[k].append(video_frame(obs[k]["rgb"][0].numpy(), obs[k]["depth"][0].numpy()))
                if bool(terminated) or bool(truncated) or steps[k] >= self.max_steps:
                    active[k] = False
                    infos[k] = info
        records = []
        t_pictures = time.perf_counter()
        for k, episode in enumerate(episodes):
            info = infos[k]
            d = float(info["distance_to_goal"][0])
            record = EpisodeRecord(
                episode_id=episode.episode_id, category=episode.goal_category, house_seed=episode.house_seed,
                success=bool(info["success"][0]), spl=float(info["spl"][0]), soft_spl=float(info["soft_spl"][0]),
                steps=steps[k], distance_to_goal=d if math.isfinite(d) else None,
                geodesic_distance=float(episode.geodesic_distance), path_length=float(info["path_length"][0]),
                called_stop=bool(info["called_stop"][0]), stop_prob=stop_probs[k],
                goal_visible=None if goal_seen[k] is None else goal_seen[k][0],
                goal_distance=None if goal_seen[k] is None else goal_seen[k][1],
                approach_steps=approached[k], walk_steps=0 if walkers is None else walkers[k].steps)
            records.append(record)
            if recorded is not None:
                self.trajectories.append(stack_steps(recorded[k]))
            if frames is not None:
                write_video(self.video_dir / f"{episode.episode_id}.mp4", frames[k])
            if self.topdown_dir is not None:
                draw_episode_topdown(envs[k].unwrapped.house, episode, poses[k], record,
                                     self.topdown_dir / f"{episode.episode_id}.png")
        finish = getattr(self.policy, "finish_episodes", None)  # e.g. the frontier agent's map pictures
        if finish is not None:
            finish(state, [e.episode_id for e in episodes], [r.success for r in records])
        end = time.perf_counter()
        self.timing["pictures"] += end - t_pictures  # with the records' few microseconds
        self.timing["total"] += end - start
        self.timing["other"] += (end - start) - sum(self.timing[k] - timed[k] for k in TIMING_PHASES)
        self.timing["steps"] += sum(steps)
        return records


def stack_steps(steps: list[dict]) -> TensorDict:
    """One recorded trajectory: the per-step rows stacked along a new leading dimension."""
    return TensorDict({key: torch.stack([s[key] for s in steps]) for key in steps[0]}, batch_size=[len(steps)])


def run_groups(runner: EpisodeRunner, order: Iterable[int], groups: Sequence[Sequence[int]],
               episodes: Sequence[Episode], seeds: Sequence[int], emit) -> None:
    """Play the groups whose indices `order` yields (a worker: as it takes them from the shared queue);
    `emit(i, record, trajectory)` per episode (trajectory None unless recording)."""
    for g in order:
        group = groups[g]
        records = runner.run_group(group, [episodes[i] for i in group], [seeds[i] for i in group])
        trajectories = runner.trajectories or [None] * len(records)
        for i, record, trajectory in zip(group, records, trajectories, strict=True):
            emit(i, record, trajectory)


def add_timing(total: dict[str, float], part: Mapping[str, float]) -> dict[str, float]:
    """Sum `EpisodeRunner.timing` dicts (one per worker) into `total`; returns it. Worker-seconds: with N
    workers the phases add up to about N times the wall time."""
    for key, value in part.items():
        total[key] = total.get(key, 0.0) + float(value)
    return total


def run_here(policy, backbones, runner_kwargs, groups, episodes, seeds, bar
             ) -> tuple[dict[int, EpisodeRecord], dict[int, TensorDict], dict[str, float]]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the kernels the workers use, so that workers=1 and workers=N agree
    if hasattr(policy, "eval"):
        policy.eval()
    records: dict[int, EpisodeRecord] = {}
    trajectories: dict[int, TensorDict] = {}
    runner = EpisodeRunner(policy, backbones, **runner_kwargs)

    def emit(i: int, record: EpisodeRecord, trajectory: TensorDict | None) -> None:
        records[i] = record
        if trajectory is not None:
            trajectories[i] = trajectory
        bar.update(1)

    try:
        run_groups(runner, range(len(groups)), groups, episodes, seeds, emit)
    finally:
        runner.close()
        torch.set_num_threads(threads)
    return records, trajectories, dict(runner.timing)

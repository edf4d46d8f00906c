"""The stage runner: one continual ObjectNav experiment, stage by stage, resumable.

For each stage of the order: demonstrations are collected if missing (torchrl, train houses), encoded once
by the frozen backbones (feature cache), the policy is trained by behaviour cloning with the strategy's
extra loss and batches, the strategy's `after_stage` runs (merge, fold LoRA, fill buffers), and the policy
is evaluated in unseen houses on every category seen so far. Each finished stage leaves
`stage_<k>/{policy.pt, strategy/, result.json}` and a `done.json` written last, so an interrupted run
resumes at the first stage without `done.json` and loses at most the stage in progress. A run folder holds
`config.json`; resuming it with another configuration is refused.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Annotated

import torch
import tyro

from agents.bc import load_policy, save_policy, train_bc
from agents.config import BcOptions, DataOptions, DecodingOptions, EvalOptions, TrainOptions
from agents.evaluation import EvaluationError, evaluate_policy
from agents.evaluation.rollout import check_compatible
from agents.feature_cache import backbone_id
from agents.hyperparams import PAPER, training_schedule
from agents.policy import PolicyConfig
from agents.registry import check_arch
from agents.stage_data import FeatureStageData
from agents.training import (
    TrainingError,
    bc_batch_size,
    check_training_options,
    goal_detector_for,
    learning_rate,
    load_backbones_for,
    new_policy,
    resolve_demo_noise,
    stage_features,
    train_steps,
)
from cnav_sapien.constants import constants_as_dict
from cnav_sapien.fileio import atomic_write_bytes, file_sha256
from cnav_sapien.presets import get_preset
from cnav_sapien.splits import check_split, check_stage_order, stage_categories
from cnav_sapien.versions import environment

from .progress_commit import CHECKPOINT, finished_stages, read_stage_done
from .report import write_report
from .results import RunResults, StageResult, save_results
from .strategies import (
    StrategyError,
    kd_distance_for_split,
    load_strategy,
    make_strategy,
    option_names,
    parse_ablations,
    resolve_method,
)
from .timing import adopted_stage_timing, stage_timing


class RunError(TrainingError):
    """A bad run configuration or a run folder that belongs to another configuration."""


@dataclass
class _RunCore:
    arch: str = "llm"
    """decoder: rnn, transformer, bev, llm"""
    method: str = "cnav"
    """finetune, lora, lwf, merge, replay, cnav, joint, a strategy installed in the entry point group
    cnav_sapien.strategies, or package.module:Class (docs/continual.md, "Write your own strategy")"""
    ablations: Annotated[tuple[str, ...], tyro.conf.arg(name="ablation")] = ()
    """C-Nav ablations: no_kd, no_fr, full, uniform, lof, cluster, frozen_encoder"""
    seed: int = 0
    """seed of training, sampling and evaluation"""
    out: str = "runs"
    """runs folder; the run goes to <out>/<arch>__<method>__<split>__<preset>__<seed>"""


@dataclass
class RunConfig(DecodingOptions, EvalOptions, BcOptions, TrainOptions, DataOptions, _RunCore):
    """One continual experiment. Everything that changes results is here and in `config.json`.

    The shared groups (`agents.config`) are flat fields: `cfg.lr`, `cfg.split`, `cfg.decoding`.
    """

    stage_order: tuple[int, ...] = (1, 2, 3, 4)
    """order in which the four stages are learned (a permutation of 1 2 3 4)"""
    run_name: str | None = None
    """the run folder's name (None: <arch>__<method>__<split>__<preset>__<seed>, see --out)"""
    first_stage_from: str | None = None
    """a run folder of the same configuration but another method whose finished stage 1 this run adopts
    instead of training it again (stage 1 is plain BC for every method); done.json records it. With
    first_stage_policy it may be a committed run folder (benchmarks/<split>-<preset>/<run>: no policy in it,
    the checkpoint is the policy), so the checkpoint is not evaluated again"""
    first_stage_policy: str | None = None
    """a policy checkpoint (e.g. a DAgger round's policy.pt) that stands in for stage 1: evaluated, the
    method's stage-1 hooks run on it, no training; it must match the run's arch, policy options (e.g.
    --goal-cues) and backbones; its sha256 is part of the run's identity, its name gets the suffix __s1policy.
    With first_stage_from as well, stage 1 (the same checkpoint, already evaluated) is taken from that run,
    which must have started from a checkpoint with the same content"""

    def name(self) -> str:
        if self.run_name:
            return self.run_name
        abl = "+".join(self.ablations)
        method = f"{self.method}-{abl}" if abl else self.method
        order = "" if tuple(self.stage_order) == (1, 2, 3, 4) else "__order" + "".join(map(str, self.stage_order))
        start = "__s1policy" if self.first_stage_policy else ""
        return f"{self.arch}__{method}__{self.split}__{self.preset}__{self.seed}{order}{start}"

    def identity(self) -> dict:
        """The fields a resumed run must share with the run folder."""
        d = asdict(self)
        for k in ("out", "run_name", "collect_workers", "eval_workers", "torch_threads", "first_stage_from"):
            d.pop(k)
        d["ablations"] = list(d["ablations"])
        d["stage_order"] = list(d["stage_order"])
        if d["decoding"] == "greedy":  # the default leaves no trace, so folders from before the option still fit
            d.pop("decoding")
            d.pop("temperature")
        for key, default in TRACELESS_DEFAULTS.items():  # likewise
            if d[key] == default:
                d.pop(key)
        path = d.pop("first_stage_policy")  # likewise when None; a given checkpoint changes every result
        if path is not None:
            # its content, not its path: a moved checkpoint still resumes, one replaced in place does not
            d["first_stage_policy_sha256"] = file_sha256(path, 16) if Path(path).is_file() else None
        return d


TRACELESS_DEFAULTS = {"stop_threshold": 0.0, "stop_gate": 0.0, "stop_distance": 0.0, "stop_approach": 0.0,
                      "stop_walk": 0.0, "demo_expert": "shortest", "length_buckets": 0}
"""options added after run folders existed: at these values `RunConfig.identity` leaves them out, so a folder
written before the option resumes"""


def validate(cfg: RunConfig) -> RunConfig:
    check_arch(cfg.arch)
    check_split(cfg.split)
    preset = get_preset(cfg.preset)
    cfg.demo_noise = resolve_demo_noise(cfg.demo_noise, preset)
    check_training_options(cfg)
    cfg.stage_order = check_stage_order(cfg.stage_order)
    cfg.ablations = parse_ablations(cfg.ablations)
    cfg.method = resolve_method(cfg.method)  # "package.module:Class" -> its registered name
    if cfg.ablations and cfg.method != "cnav":
        raise RunError(f"ablations {list(cfg.ablations)} only apply to method 'cnav' (got {cfg.method!r})")
    if cfg.batch_size is not None and cfg.batch_size < 1:
        raise RunError(f"batch_size must be >= 1 (got {cfg.batch_size})")
    strategy = make_strategy(cfg.method, ablations=cfg.ablations, arch=cfg.arch)  # validates method / arch pairing
    if cfg.first_stage_policy:
        if not Path(cfg.first_stage_policy).is_file():
            raise RunError(f"first_stage_policy {cfg.first_stage_policy}: no such checkpoint file")
        if not strategy.first_stage_is_plain_bc():
            raise RunError(f"first_stage_policy: method {cfg.method!r} does not train plain BC in its first stage, "
                           "so a policy trained elsewhere cannot stand in for it")
    return cfg


def _write_json(path: Path, data: dict) -> None:
    atomic_write_bytes(path, (json.dumps(data, indent=1) + "\n").encode())


def config_mismatch(stored: dict, cfg: RunConfig, backbones_id: str | None, *, ignore: tuple[str, ...] = ()
                    ) -> str | None:
    """Why a run folder's `config.json` (`stored`) does not fit `cfg`, as the end of a sentence ("belongs to
    another configuration (differs in: ...)" / "was trained with backbones ..."), or None when it fits.
    Identity fields in `ignore` may differ; `backbones_id=None` skips the backbone check."""
    mine = {k: v for k, v in cfg.identity().items() if k not in ignore}
    theirs = {k: v for k, v in stored.get("identity", {}).items() if k not in ignore}
    if mine != theirs:
        diff = sorted(k for k in mine.keys() | theirs.keys() if mine.get(k) != theirs.get(k))
        return f"belongs to another configuration (differs in: {', '.join(diff)})"
    if backbones_id is not None and stored.get("backbones_id") != backbones_id:
        return f"was trained with backbones {stored.get('backbones_id')}, not {backbones_id}"
    return None


def prepare_run_dir(cfg: RunConfig, backbones_id: str | None = None, *, create: bool = True) -> Path:
    """The run folder; a new one gets `config.json` (identity, constants, backbone id), an existing one must
    match it. `backbones_id` (`agents.feature_cache.backbone_id`) catches a resume after the default weights
    changed, which the identity alone (``backbones: null``) cannot. `create=False` only checks (a grid checks
    all its folders before running any, and must not write a config without the backbone id)."""
    run_dir = Path(cfg.out) / cfg.name()
    config_path = run_dir / "config.json"
    if config_path.exists():
        mismatch = config_mismatch(json.loads(config_path.read_text()), cfg, backbones_id)
        if mismatch:
            raise RunError(f"run folder {run_dir} {mismatch}; use another --out or --run-name")
    elif create:
        run_dir.mkdir(parents=True, exist_ok=True)
        _write_json(config_path, {"identity": cfg.identity(), "constants": run_constants(),
                                  "backbones_id": backbones_id, "environment": environment()})
    return run_dir


def demonstration_summary(data: FeatureStageData) -> dict[str, dict[str, float]]:
    """Per category (its index as a string) the number of a stage's demonstrations and their mean length:
    all that the raw-replay reference (`raw_replay_bytes`) reads of a stage's data. Each finished stage
    records it in `done.json`, so a resumed run reports the reference without loading the finished stages'
    demonstrations again (`Strategy.needs_finished_stage_data`)."""
    lengths: dict[int, list[int]] = {}
    for t in data.cache.trajectories:
        lengths.setdefault(int(t["category"]), []).append(int(t["length"]))
    return {str(c): {"trajectories": len(ls), "mean_length": sum(ls) / len(ls)} for c, ls in sorted(lengths.items())}


def raw_replay_bytes(summaries: list[dict[str, dict[str, float]] | None], image_size: int,
                     per_category: int) -> int:
    """Bytes that raw-trajectory replay of `per_category` trajectories per seen category would store
    (RGB uint8 + depth float32 per frame, plus the small per-step keys), from the demos' mean lengths of the
    stages whose demonstrations the run loaded or whose `done.json` recorded them (`demonstration_summary`,
    None for a stage neither loaded nor recorded; a method that keeps no data skips a
    given stage 1's: then the reference covers stages 2-4 only; the methods that compare against it, replay
    and cnav, load or record them all)."""
    frame = image_size * image_size * 3 + image_size * image_size * 4 + 64
    total = 0
    for summary in summaries:
        if summary is None:  # a stage whose demonstrations the run never loaded (`needs_untrained_stage_data`)
            continue
        for entry in summary.values():
            total += int(min(per_category, entry["trajectories"]) * entry["mean_length"] * frame)
    return total


def stage_seed(seed: int, index: int) -> int:
    """The torch seed of stage position `index` > 0 (dropout, LoRA dropout, anything drawing from torch's global
    generator). Why per stage: a run resumes at its first unfinished stage in a fresh process; seeding each
    stage makes that stage's training the same whether or not the run was interrupted before it. Stage 1
    continues the run's start (`torch.manual_seed(seed)`, then backbones and policy initialisation)."""
    return 1000 * int(seed) + int(index)


def run_stages(cfg: RunConfig, *, progress: bool = True) -> dict:
    """Runs (or resumes) the experiment; returns the results dict (also in `<run>/results.json`)."""
    cfg = validate(cfg)
    preset = get_preset(cfg.preset)
    torch.set_num_threads(cfg.torch_threads)
    torch.manual_seed(cfg.seed)
    backbones = load_backbones_for(cfg)  # after the seed, as before: building the CNNs draws random numbers
    detector = goal_detector_for(cfg)
    first_policy = load_first_stage_policy(cfg, backbones) if cfg.first_stage_policy else None  # before any work
    run_dir = prepare_run_dir(cfg, backbone_id(backbones))
    if cfg.first_stage_from and not (run_dir / "stage_1" / "done.json").exists():
        check_first_stage_source(cfg, Path(cfg.first_stage_from), backbone_id(backbones))  # before any work
    check_resumable(run_dir)  # a folder restored without its last checkpoint fails now, not after the demos
    policy = new_policy(cfg.arch, backbones, cfg.policy_overrides, detector)
    strategy = make_strategy(cfg.method, ablations=cfg.ablations, arch=cfg.arch, seed=cfg.seed,
                             **_strategy_options(cfg, preset))
    stage_results: list[dict] = []
    stages_data: list[FeatureStageData | None] = []
    summaries: list[dict | None] = []  # `demonstration_summary` per stage, for the raw-replay reference
    seen: list[str] = []
    resume_from: Path | None = None  # the last finished stage so far: its policy and strategy continue the run
    for k, stage in enumerate(cfg.stage_order):
        new = list(stage_categories(cfg.split, stage))
        seen += new
        stage_dir = run_dir / f"stage_{k + 1}"
        t_data = time.perf_counter()
        # a given or adopted stage 1 is never trained, finished or not: a resumed run skips its demonstrations
        # as the first start did (else a resume of a finetune run collects 1,200 trajectories nobody reads)
        untrained = k == 0 and (first_policy is not None or bool(cfg.first_stage_from))
        finished = read_stage_done(stage_dir)
        if untrained and not strategy.needs_untrained_stage_data():
            data = None  # nothing reads this stage's demonstrations: not collected, not encoded
            print(f"stage {k + 1} ({stage}) is not trained and {cfg.method} keeps no data: its demonstrations "
                  "are not loaded")
        elif (finished is not None and "demonstrations" in finished
              and not strategy.needs_finished_stage_data()):
            data = None  # finished before: the run continues from its checkpoint, which needs none of them
            print(f"stage {k + 1} ({stage}) is finished and {cfg.method} continues from its checkpoint: its "
                  "demonstrations are not loaded again")
        else:  # unfinished, read again by the method, or finished before summaries were recorded
            data = stage_features(cfg, stage, backbones)
            data.previous = [d for d in stages_data if d is not None]
        data_seconds = time.perf_counter() - t_data
        stages_data.append(data)
        recorded = (finished or {}).get("demonstrations")  # None where not recorded or not loaded
        summaries.append(demonstration_summary(data) if data is not None else recorded)
        if finished is not None:
            stage_results.append(json.loads((stage_dir / "result.json").read_text()))
            resume_from = stage_dir
            print(f"stage {k + 1} ({stage}: {', '.join(new)}) already done; resuming after it")
            continue
        if resume_from is not None:
            policy, strategy = load_finished_stage(resume_from, cfg.arch)
            resume_from = None
        shutil.rmtree(stage_dir, ignore_errors=True)  # a half-finished stage is redone from its start
        if k == 0 and cfg.first_stage_from:
            policy, result = adopt_first_stage(cfg, Path(cfg.first_stage_from), strategy, data, stage_dir,
                                               backbone_id(backbones), given_policy=first_policy,
                                               data_seconds=data_seconds, demonstrations=summaries[-1])
            stage_results.append(result)
            print(f"stage 1 ({stage}: {', '.join(new)}) adopted from {cfg.first_stage_from}: SR {result['sr']:.1f}")
            continue
        t0 = time.perf_counter()
        done = {"stage": stage, "index": k + 1, "demonstrations": summaries[-1]}
        given = k == 0 and first_policy is not None
        if given:  # stage 1 is the given checkpoint: the strategy's hooks run on it (buffers, memories), no training
            policy = first_policy
            done["first_stage_policy"] = cfg.first_stage_policy
        if k > 0:  # a later stage draws from its own seed, so a resumed run trains it as an uninterrupted one
            torch.manual_seed(stage_seed(cfg.seed, k))
        strategy.before_stage(k, policy, data)
        if given:
            log = {"steps": 0, "final": {}, "history": []}
        else:
            batch_size = bc_batch_size(cfg)
            steps = train_steps(cfg, len(strategy.training_batches(data, batch_size)))
            lr = learning_rate(cfg)
            log = train_bc(policy, partial(strategy.training_batches, data, batch_size), steps=steps,
                           lr=lr, extra_loss=strategy.extra_loss, progress=progress)
        strategy.after_stage(k, policy, data)
        train_seconds = time.perf_counter() - t0
        policy.eval()
        evaluation = evaluate_policy(policy, backbones, split=cfg.split, preset=cfg.preset, categories=seen,
                                     workers=cfg.eval_workers, seed=cfg.seed, library=cfg.library,
                                     max_steps=cfg.eval_max_steps or preset.eval_max_steps,
                                     episodes_limit=cfg.eval_episodes_per_category, progress=progress,
                                     decoding_options=cfg.decoding_options())
        result = StageResult.from_eval(stage, seen, new, evaluation.per_category, train_seconds).to_json()
        result["train_steps"] = log["steps"]
        result["train_loss"] = log["final"].get("loss")
        result["train_terms"] = final_loss_terms(log["history"])
        result["timing_s"] = stage_timing(data_seconds, train_seconds, evaluation)
        save_stage(stage_dir, policy, strategy, result, evaluation.to_json(), done, backbone_id(backbones))
        stage_results.append(result)
        print(f"stage {k + 1} ({stage}: {', '.join(new)}): SR {result['sr']:.1f}  SPL {result['spl']:.1f}")
    if resume_from is not None:  # every stage was finished before this call: the last one's strategy reports
        policy, strategy = load_finished_stage(resume_from, cfg.arch)
    memory = strategy.memory_report()
    memory["raw_replay_bytes"] = raw_replay_bytes(summaries, preset.image_size, _per_category(cfg, preset))
    results = RunResults(
        arch=cfg.arch, method=cfg.method, split=cfg.split, preset=cfg.preset, seed=cfg.seed,
        stages=[StageResult.from_json(r) for r in stage_results], memory=memory, ablations=list(cfg.ablations),
        stage_order=list(cfg.stage_order), hyperparameters={**cfg.identity(), "constants": run_constants(),
                                                            **_first_stage_provenance(run_dir)},
    ).finalize()
    save_results(run_dir / "results.json", results)
    write_report(run_dir)
    return results.to_json()


def load_finished_stage(stage_dir: Path, arch: str):
    """(policy, strategy) of the finished stage `stage_dir`, where a resumed run continues. Only the last
    finished stage's are read, so a run folder restored from a progress commit (`continual.progress_commit`,
    which keeps them for that stage only) resumes like the folder it was taken from."""
    _require_checkpoint(stage_dir)
    return load_policy(stage_dir / "policy.pt", arch), load_strategy(stage_dir / "strategy")


def _require_checkpoint(stage_dir: Path) -> None:
    """One line when the finished stage `stage_dir` lacks the checkpoint a resume continues from."""
    missing = [name for name in CHECKPOINT if not (stage_dir / name).exists()]
    if missing:
        raise RunError(f"{stage_dir} is finished (done.json) but has no {' or '.join(missing)} to continue from")


def check_resumable(run_dir: Path) -> None:
    """One line when the last finished stage of `run_dir` (`stage_<k>/done.json` for k = 1..n) lacks the
    checkpoint a resume continues from (`load_finished_stage`), checked before any collection or encoding."""
    k = finished_stages(run_dir)
    if k:
        _require_checkpoint(run_dir / f"stage_{k}")


def final_loss_terms(history: list[dict], tail: float = 0.1) -> dict[str, float]:
    """Each logged loss term (bc_loss, kd_loss, fr_loss, lwf_kl, loss) averaged over the last `tail` of the
    training log: what the stage's objective was made of at the end (one batch's value is too noisy)."""
    if not history:
        return {}
    last = history[-max(1, int(len(history) * tail)):]
    keys = [k for k in last[-1] if k not in ("step", "lr")]
    return {k: sum(h[k] for h in last if k in h) / sum(k in h for h in last) for k in keys}


def save_stage(stage_dir: Path, policy, strategy, result: dict, evaluation: dict, done: dict,
               backbones_id: str | None = None) -> None:
    """A finished stage's folder: policy (with the id of the backbones it was trained on), strategy state,
    result and evaluation, then `done.json` last (its presence is what a resume trusts)."""
    stage_dir.mkdir(parents=True, exist_ok=True)
    save_policy(stage_dir / "policy.pt", policy, backbones_id=backbones_id)
    strategy.save(stage_dir / "strategy")
    _write_json(stage_dir / "result.json", result)
    _write_json(stage_dir / "evaluation.json", evaluation)
    _write_json(stage_dir / "done.json", {**done, "environment": environment()})


FIRST_STAGE_FREE_FIELDS = ("method", "ablations")
"""identity fields in which a run may differ from the run whose first stage it adopts"""


def adopt_first_stage(cfg: RunConfig, source: Path, strategy, data, stage_dir: Path, backbones_id: str,
                      given_policy=None, data_seconds: float = 0.0, demonstrations: dict | None = None):
    """Take the finished first stage of the run folder `source` instead of training it again.

    Why this is exact: at stage 0 every strategy whose `first_stage_is_plain_bc()` is true trains plain
    behaviour cloning (no teacher, no buffer yet, the stage's own batches; LoRA only with its default
    `first_stage_full`), so, with the same seed and data, its stage-1 policy is bitwise the source's, and so is
    the evaluation. The strategy's own `after_stage(0)` then runs here on that policy (filling cnav's feature
    buffer or replay's memory with this run's options). Refused (one line) when the source belongs to another
    configuration (anything but method and ablations), used other backbones, has no finished first stage, or
    when either strategy's first stage is not plain BC. Later stages start from a fresh process RNG, as after
    any resume. `done.json` records the source. A run with a `first_stage_policy` adopts only from a run that
    started from a checkpoint of the same content (its sha256 is in both identities), so a grid evaluates a
    given stage-1 checkpoint once per seed.

    `given_policy`: the run's loaded `first_stage_policy`. Then the source started from a checkpoint of the same
    content (the identities match), no strategy trained either stage 1, and the source need only hold its
    evaluation: a committed run folder (`scripts/commit_run.py`: config.json, results.json,
    stage_1/evaluation.json, no policy or strategy) serves, so a later session does not evaluate the same
    checkpoint on the same episodes again (~4 min of a `small` run)."""
    check_first_stage_source(cfg, source, backbones_id)
    if given_policy is not None:
        policy = given_policy
    else:
        try:
            source_strategy = load_strategy(source / "stage_1" / "strategy")
        except (StrategyError, FileNotFoundError, OSError) as e:
            raise RunError(f"first_stage_from {source}: cannot read its stage-1 strategy ({e})") from None
        for who, s in (("this run's", strategy), (f"the source's ({source_strategy.name})", source_strategy)):
            if not s.first_stage_is_plain_bc():
                raise RunError(f"first_stage_from: {who} strategy does not train plain BC in its first stage, "
                               "so the first stage cannot be shared")
        policy = load_policy(source / "stage_1" / "policy.pt", cfg.arch)
    strategy.before_stage(0, policy, data)
    strategy.after_stage(0, policy, data)
    result = {**_first_stage_result(source), "timing_s": adopted_stage_timing(data_seconds)}
    evaluation = json.loads((source / "stage_1" / "evaluation.json").read_text())
    save_stage(stage_dir, policy, strategy, result, evaluation,
               {"stage": cfg.stage_order[0], "index": 1, "adopted_from": str(source),
                "demonstrations": demonstrations}, backbones_id)
    return policy, result


def check_first_stage_source(cfg: RunConfig, source: Path, backbones_id: str | None) -> None:
    """One line where `source` cannot give this run its stage 1: not a run folder with a finished, evaluated
    stage 1, or one of another configuration (anything but method and ablations) or backbones. `run_stages`
    calls it before any collection, so a wrong folder fails in seconds, not after an hour of demonstrations."""
    config_path = source / "config.json"
    if not all(p.exists() for p in (config_path, source / "stage_1" / "done.json",
                                    source / "stage_1" / "evaluation.json")):
        raise RunError(f"first_stage_from {source}: not a run folder with a finished stage 1 "
                       f"(needs {config_path.name}, stage_1/done.json and stage_1/evaluation.json)")
    if not cfg.first_stage_policy and not all((source / "stage_1" / name).exists() for name in ("policy.pt",
                                                                                                 "strategy")):
        raise RunError(f"first_stage_from {source}: its stage 1 has no policy.pt and strategy/ to adopt (a committed "
                       "or progress-committed folder serves only together with --first-stage-policy)")
    mismatch = config_mismatch(json.loads(config_path.read_text()), cfg, backbones_id, ignore=FIRST_STAGE_FREE_FIELDS)
    if mismatch:
        raise RunError(f"first_stage_from {source} {mismatch}")


def _first_stage_result(source: Path) -> dict:
    """Stage 1's result record of the run folder `source`: its stage_1/result.json, or in a committed folder
    (which keeps no per-stage result files) the first stage of its results.json."""
    path = source / "stage_1" / "result.json"
    if path.exists():
        return json.loads(path.read_text())
    results = source / "results.json"
    if not results.exists():
        raise RunError(f"first_stage_from {source}: no stage_1/result.json nor results.json to take stage 1's "
                       "result from")
    return json.loads(results.read_text())["stages"][0]


def _first_stage_provenance(run_dir: Path) -> dict:
    """`{"first_stage_adopted_from": <run folder>}` when stage 1 was adopted (`stage_1/done.json` says so, also
    after a resume without the flag), else {}: results.json and report.md then show where stage 1 came from.
    (A `first_stage_policy` is part of the identity, so it is in the hyper-parameters already.)"""
    done = read_stage_done(run_dir / "stage_1") or {}
    return {"first_stage_adopted_from": done["adopted_from"]} if "adopted_from" in done else {}


def load_first_stage_policy(cfg: RunConfig, backbones):
    """The `first_stage_policy` checkpoint, checked to be what this run would train at stage 1: the run's arch,
    the policy config the run builds (backbone sizes and `policy_overrides` such as goal cues) and, where the
    checkpoint records them, the run's backbones. Why: a stronger stage-1 policy trained outside the stage
    runner (e.g. `scripts/dagger.py`) can then start every method's continual run from the same point."""
    policy = load_policy(cfg.first_stage_policy, cfg.arch)
    want = asdict(PolicyConfig(rgb_dim=backbones.rgb_dim, depth_dim=backbones.depth_dim, **cfg.policy_overrides))
    have = asdict(policy.config)
    if have != want:
        diff = sorted(k for k in want if have.get(k) != want[k])
        raise RunError(f"first_stage_policy {cfg.first_stage_policy} was built with another policy config "
                       f"(differs in: {', '.join(diff)})")
    try:
        check_compatible(policy, backbones, cfg.eval_max_steps or get_preset(cfg.preset).eval_max_steps)
    except EvaluationError as e:
        raise RunError(f"first_stage_policy {cfg.first_stage_policy}: {e}") from None
    return policy


def run_constants() -> dict:
    """The constants a run logs in `config.json` / `results.json`: the simulator's and the paper's training
    hyper-parameters (the keys runs have always had: nav, paper, search_expert)."""
    return {**constants_as_dict(), "paper": asdict(PAPER)}


def _per_category(cfg: RunConfig, preset) -> int:
    return training_schedule(cfg.preset).replay_per_category


def _strategy_options(cfg: RunConfig, preset) -> dict:
    names = set(option_names(cfg.method))
    opts = {}
    if "per_category" in names:
        opts["per_category"] = _per_category(cfg, preset)
    if "kd_distance" in names:
        opts["kd_distance"] = kd_distance_for_split(cfg.split)
    return opts

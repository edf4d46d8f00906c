"""Continual-learning strategies: one class per method behind the `Strategy` hooks, and their registry.

| method   | class              | what it does between / during stages                                      |
|----------|--------------------|---------------------------------------------------------------------------|
| finetune | FinetuneStrategy   | nothing (lower bound)                                                     |
| lora     | LoRAStrategy       | adapters on the linear layers from stage 1 on, folded after each stage    |
| lwf      | LwFStrategy        | 0.2 * KL(previous-stage logits || current logits) on current data         |
| merge    | MergeStrategy      | after stages >= 1: weights = 0.7 current + 0.3 previous                   |
| replay   | ReplayStrategy     | p raw trajectories per category, mixed into later stages' batches         |
| cnav     | CNavStrategy       | L_curr + 5 L_KD (encoder features) + 5 L_FR (LOF keyframe feature buffer) |
| joint    | JointStrategy      | every stage trains on all stages' data so far (upper bound)               |

Ablations (cnav only): no_kd, no_fr, full / uniform / lof / cluster (keyframe sampling), frozen_encoder;
the retention ratio is the `retention` option.

The registry `STRATEGIES` maps a method name to its class; `register_strategy(name, cls)` adds one (the
built-ins above are registered the same way). A strategy outside this repository is found by name in any
process, worker processes and the scripts included, when its package declares it in the entry point group
`cnav_sapien.strategies` (loaded when the name is first looked up), or when it is given as
"package.module:Class" (`resolve_method`).

Examples:
    >>> from continual.strategies import make_strategy
    >>> make_strategy("cnav", ablations=("no_kd", "uniform"), per_category=4).ablations
    ('no_kd', 'uniform')
    >>> make_strategy("cnav", ablations="uniform,cluster")
    Traceback (most recent call last):
    ...
    continual.strategies.base.StrategyError: conflicting ablations 'uniform' and 'cluster' (both set sampling)
"""

from __future__ import annotations

import importlib
import importlib.metadata
import inspect
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from agents.registry import check_arch

from .base import (
    CumulativeStageData,
    InMemoryStageData,
    MixedBatches,
    StageData,
    Strategy,
    StrategyError,
    read_summary,
    sample_per_category,
)
from .cnav import (
    KD_DISTANCE_BY_SPLIT,
    KD_DISTANCES,
    SAMPLINGS,
    CNavStrategy,
    feature_distillation_loss,
    feature_replay_loss,
    kd_distance_for_split,
)
from .finetune import FinetuneStrategy
from .joint import JointStrategy
from .lora import LORA_ARCHS, LoRAStrategy, check_lora_arch, lora_targets
from .lwf import LwFStrategy, lwf_kl
from .merge import MergeStrategy, merge_state_dicts
from .replay import ReplayStrategy

ENTRY_POINT_GROUP = "cnav_sapien.strategies"
"""entry point group of out-of-tree strategies: `name = "package.module:Class"`"""
STRATEGIES: dict[str, type[Strategy]] = {}
"""the registry, name -> class: fill it with `register_strategy`"""
_NAME = re.compile(r"[a-z][a-z0-9]*(_[a-z0-9]+)*")
ABLATION_OPTIONS: dict[str, dict[str, Any]] = {
    "no_kd": {"kd": False},
    "no_fr": {"fr": False},
    **{sampling: {"sampling": sampling} for sampling in SAMPLINGS},
    "frozen_encoder": {"frozen_encoder": True},
}
ABLATIONS: tuple[str, ...] = tuple(ABLATION_OPTIONS)


def import_path(cls: type) -> str:
    """"module:QualName" of a class, which `resolve_method` (and so a worker process) imports."""
    return f"{cls.__module__}:{cls.__qualname__}"


def register_strategy(name: str, cls: type[Strategy] | None = None) -> Any:
    """Register `cls` (a `Strategy` subclass whose `name` is `name`) as the method `name`, for `make_strategy`,
    `load_strategy`, the stage runner and the scripts; returns `cls`. Without `cls`, a class decorator.

    Registering the class a name already has is a no-op (a module imported again); another class under a
    taken name, a class that is not a Strategy, or a name that is not lower_snake_case is a `StrategyError`.

    Examples:
        >>> from continual.strategies import FinetuneStrategy, register_strategy
        >>> register_strategy("finetune", FinetuneStrategy)  # registered already: a no-op
        <class 'continual.strategies.finetune.FinetuneStrategy'>
        >>> register_strategy("cnav", FinetuneStrategy)
        Traceback (most recent call last):
        ...
        continual.strategies.base.StrategyError: cannot register FinetuneStrategy as 'cnav': its `name` is 'finetune'
    """
    if cls is None:
        return lambda c: register_strategy(name, c)
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise StrategyError(f"strategy name {name!r} must be lower_snake_case (letters, digits, single underscores)")
    if not (isinstance(cls, type) and issubclass(cls, Strategy)) or cls is Strategy:
        raise StrategyError(f"cannot register {cls!r} as method {name!r}: not a subclass of "
                            "continual.strategies.Strategy")
    if cls.name != name:
        raise StrategyError(f"cannot register {cls.__name__} as {name!r}: its `name` is {cls.name!r}")
    known = STRATEGIES.get(name)
    if known is not None and import_path(known) != import_path(cls):
        raise StrategyError(f"method {name!r} is already registered ({import_path(known)})")
    STRATEGIES[name] = cls
    return cls


for _cls in (FinetuneStrategy, LoRAStrategy, LwFStrategy, MergeStrategy, ReplayStrategy, CNavStrategy,
             JointStrategy):
    register_strategy(_cls.name, _cls)
del _cls
METHODS: tuple[str, ...] = tuple(STRATEGIES)
"""the built-in methods, in the paper's order (`available_methods()` adds registered and installed ones)"""


def _entry_points() -> dict[str, importlib.metadata.EntryPoint]:
    return {ep.name: ep for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP)}


def available_methods() -> tuple[str, ...]:
    """Every method name `make_strategy` accepts: the built-ins (METHODS), those registered in this process,
    then the entry points of installed packages not loaded yet."""
    return tuple(dict.fromkeys([*STRATEGIES, *_entry_points()]))


def strategy_class(method: str) -> type[Strategy]:
    """The class registered as `method`, loading the entry point of that name if none is registered yet."""
    if method not in STRATEGIES:
        entry_point = _entry_points().get(method)
        if entry_point is None:
            raise StrategyError(f"unknown method {method!r} (expected one of: {', '.join(available_methods())})")
        try:
            cls = entry_point.load()
        except Exception as e:  # a broken plug-in is one line that names it
            raise StrategyError(f"cannot load method {method!r} from entry point {entry_point.value!r} "
                                f"({type(e).__name__}: {e})") from None
        register_strategy(method, cls)
    return STRATEGIES[method]


def resolve_method(spec: str) -> str:
    """The method name of `spec`: a registered or installed name as it is; "package.module:Class" imports the
    module, registers `Class` under its `name` (unless the module did) and returns that name."""
    if ":" not in spec:
        strategy_class(spec)
        return spec
    module_name, _, qualname = spec.partition(":")
    try:
        obj: Any = importlib.import_module(module_name)
    except ImportError as e:
        raise StrategyError(f"method {spec!r}: cannot import module {module_name!r} ({e})") from None
    for part in qualname.split("."):
        if not hasattr(obj, part):
            raise StrategyError(f"method {spec!r}: module {module_name!r} has no {qualname!r}")
        obj = getattr(obj, part)
    if not (isinstance(obj, type) and issubclass(obj, Strategy)):
        raise StrategyError(f"method {spec!r} is not a subclass of continual.strategies.Strategy")
    register_strategy(obj.name, obj)
    return obj.name


def worker_import_paths(methods: Iterable[str]) -> dict[str, str]:
    """{method: "module:Class"} for the non-built-in `methods`, so that a worker process (spawned, or a Ray
    task), which does not see registrations made at run time here, can `import_strategies` them; a class that
    cannot be imported there (defined inside a function) is a `StrategyError`."""
    paths = {}
    for method in dict.fromkeys(methods):
        if method in METHODS:
            continue
        path = import_path(strategy_class(method))
        if "<locals>" in path:
            raise StrategyError(f"method {method!r} is defined inside a function ({path}): worker processes "
                                f"cannot import it; define it at module level or declare it in the entry point "
                                f"group {ENTRY_POINT_GROUP}")
        paths[method] = path
    return paths


def import_strategies(paths: dict[str, str]) -> None:
    """Register, in this process, the strategies `worker_import_paths` named ({method: "module:Class"})."""
    for method, path in paths.items():
        if method not in STRATEGIES and (found := resolve_method(path)) != method:
            raise StrategyError(f"{path} is the method {found!r}, not {method!r}")


__all__ = [
    "ABLATIONS", "ABLATION_OPTIONS", "ENTRY_POINT_GROUP", "KD_DISTANCES", "KD_DISTANCE_BY_SPLIT", "LORA_ARCHS",
    "METHODS", "SAMPLINGS", "STRATEGIES", "CNavStrategy", "CumulativeStageData", "FinetuneStrategy",
    "InMemoryStageData", "JointStrategy", "LoRAStrategy", "LwFStrategy", "MergeStrategy", "MixedBatches",
    "ReplayStrategy", "StageData", "Strategy", "StrategyError", "available_methods",
    "check_lora_arch", "feature_distillation_loss", "feature_replay_loss", "import_path",
    "import_strategies", "kd_distance_for_split", "load_strategy", "lora_targets", "lwf_kl", "make_strategy",
    "merge_state_dicts", "option_names", "parse_ablations", "read_summary", "register_strategy", "resolve_method",
    "sample_per_category", "strategy_class", "worker_import_paths",
]


def option_names(method: str) -> tuple[str, ...]:
    """The keyword options `make_strategy(method, ...)` accepts."""
    params = inspect.signature(strategy_class(method).__init__).parameters
    return tuple(name for name, p in params.items() if p.kind is p.KEYWORD_ONLY)


def parse_ablations(ablations: str | Iterable[str]) -> tuple[str, ...]:
    """Ablation names from a tuple or a comma-separated string ("no_kd,uniform"), checked, in order."""
    names = [a.strip() for a in ablations.split(",")] if isinstance(ablations, str) else list(ablations)
    names = [a for a in names if a]
    for name in names:
        if name not in ABLATION_OPTIONS:
            raise StrategyError(f"unknown ablation {name!r} (expected one of: {', '.join(ABLATIONS)})")
    return tuple(dict.fromkeys(names))


def make_strategy(method: str, *, ablations: str | Iterable[str] = (), arch: str | None = None,
                  **options: Any) -> Strategy:
    """The strategy of `method` (a registered name, `available_methods()`) with `options` (its constructor's
    keyword arguments).

    `ablations` (cnav only) are names from ABLATIONS, turned into cnav options (`no_kd` -> `kd=False`, ...);
    an ablation and an explicit option that disagree, or two sampling ablations, are refused. With `arch`,
    a method that cannot handle the arch is refused here rather than at the first stage (lora + rnn).
    """
    cls = strategy_class(method)
    names = parse_ablations(ablations)
    if names and method != "cnav":
        raise StrategyError(f"ablations are only valid for method 'cnav', got method {method!r} with "
                            f"ablations {', '.join(names)}")
    allowed = option_names(method)
    for key in options:
        if key not in allowed:
            raise StrategyError(f"unknown option {key!r} for method {method!r} "
                                f"(expected some of: {', '.join(allowed)})")
    from_ablations: dict[str, tuple[str, Any]] = {}
    for name in names:
        for key, value in ABLATION_OPTIONS[name].items():
            if key in from_ablations and from_ablations[key][1] != value:
                raise StrategyError(f"conflicting ablations {from_ablations[key][0]!r} and {name!r} (both set {key})")
            from_ablations[key] = (name, value)
            if key in options and options[key] != value:
                raise StrategyError(f"ablation {name!r} conflicts with option {key}={options[key]!r}")
    if arch is not None:
        check_arch(arch)
        if method == "lora":
            check_lora_arch(arch)
    kwargs = {**options, **{key: value for key, (_, value) in from_ablations.items()}}
    return cls(**kwargs)


def load_strategy(directory: str | Path, **overrides: Any) -> Strategy:
    """Rebuild the strategy `Strategy.save` wrote to `directory` (method and options from its
    `strategy.json`) and load its state; `overrides` replace options that may change on resume
    (`scratch_dir`)."""
    summary = read_summary(directory)
    strategy = make_strategy(summary["method"], **{**summary["options"], **overrides})
    strategy.load(directory)
    return strategy

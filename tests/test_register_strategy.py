"""An out-of-tree strategy: registered from here, run through `run_stages` on the tiny preset, found by worker
processes and through an entry point; the registry's one-line errors."""

from __future__ import annotations

import multiprocessing as mp
import sys
from typing import ClassVar

import pytest
import torch

import continual.strategies as strategies
from continual.results import load_results
from continual.runner import RunConfig, run_stages, validate
from continual.strategies import (
    ENTRY_POINT_GROUP,
    FinetuneStrategy,
    Strategy,
    StrategyError,
    available_methods,
    import_strategies,
    load_strategy,
    make_strategy,
    register_strategy,
    resolve_method,
    worker_import_paths,
)

MODULE = __name__  # how pytest imported this file ("test_register_strategy"); a spawned worker imports it so


class AnchorStrategy(Strategy):
    """L2-SP: coef * squared distance of the weights to where the previous stage left them."""

    name: ClassVar[str] = "anchor"

    def __init__(self, *, coef: float = 0.01, seed: int = 0) -> None:
        super().__init__(seed=seed)
        self.coef = coef
        self.anchor: dict[str, torch.Tensor] | None = None

    def prepare_stage(self, stage_index, policy, stage_data):
        self.anchor = None if stage_index == 0 else {n: p.detach().clone() for n, p in policy.named_parameters()}

    def extra_loss(self, policy, batch, out):
        if self.anchor is None:
            return out["logits"].new_zeros(()), {}
        term = sum(((p - self.anchor[n]) ** 2).sum() for n, p in policy.named_parameters())
        return self.coef * term, {"anchor_loss": float(term.detach())}

    def finish_stage(self, stage_index, policy, stage_data):
        self.anchor = None


@pytest.fixture
def registry(monkeypatch):
    """A copy of the registry for one test, so that nothing registered here leaks into other tests."""
    monkeypatch.setattr(strategies, "STRATEGIES", dict(strategies.STRATEGIES))
    return strategies.STRATEGIES


@pytest.fixture(scope="module")
def anchor_run(tmp_path_factory):
    """The registered out-of-tree strategy through the stage runner: four tiny stages, two steps each."""
    mp_registry = pytest.MonkeyPatch()
    mp_registry.setattr(strategies, "STRATEGIES", dict(strategies.STRATEGIES))
    register_strategy("anchor", AnchorStrategy)
    cfg = RunConfig(arch="transformer", method="anchor", split="hm3d", preset="tiny",
                    out=str(tmp_path_factory.mktemp("anchor") / "runs"), max_train_steps=2,
                    eval_episodes_per_category=1, eval_max_steps=25)
    results = run_stages(cfg, progress=False)
    yield cfg, results
    mp_registry.undo()


def test_registered_strategy_runs_through_run_stages_on_tiny(anchor_run):
    from pathlib import Path

    cfg, results = anchor_run
    run_dir = Path(cfg.out) / cfg.name()
    assert run_dir.name == "transformer__anchor__hm3d__tiny__0"
    loaded = load_results(run_dir / "results.json")  # the results contract holds for any method
    assert loaded.method == "anchor" and [s.stage for s in loaded.stages] == [1, 2, 3, 4]
    terms = [s["train_terms"] for s in results["stages"]]
    assert "anchor_loss" not in terms[0] and all("anchor_loss" in t for t in terms[1:])  # its hooks ran
    resumed = load_strategy(run_dir / "stage_4" / "strategy")  # rebuilt by name from strategy.json
    assert type(resumed) is AnchorStrategy and resumed.completed == [0, 1, 2, 3]
    again = run_stages(cfg, progress=False)  # a finished run resumes through the registry too
    assert again["stages"] == results["stages"]


def test_registered_strategy_in_a_benchmark_grid(anchor_run):
    """The grid takes the registered name (here: tabulates the finished run; a method the paper's table does
    not know gets its own row)."""
    from dataclasses import replace

    from continual.benchmark import parse_method, run_benchmark

    cfg, results = anchor_run
    assert parse_method("anchor") == ("anchor", ())
    assert parse_method(f"{MODULE}:AnchorStrategy") == (f"{MODULE}:AnchorStrategy", ())
    assert parse_method("cnav:no_kd") == ("cnav", ("no_kd",))
    out_dir = run_benchmark([cfg.arch], ["anchor"], split=cfg.split, preset=cfg.preset, out=cfg.out,
                            base=replace(cfg))
    table = (out_dir / "benchmark.md").read_text()
    assert any("anchor" in line and f"{results['avg']['sr']:.1f}" in line for line in table.splitlines()), table


def test_a_module_class_path_resolves_to_the_registered_name(registry, tmp_path):
    cfg = validate(RunConfig(arch="transformer", method=f"{MODULE}:AnchorStrategy", preset="tiny",
                             out=str(tmp_path)))
    assert cfg.method == "anchor" and cfg.name().startswith("transformer__anchor__")
    assert registry["anchor"] is AnchorStrategy and "anchor" in available_methods()
    assert resolve_method("anchor") == "anchor"
    with pytest.raises(StrategyError, match=r"cannot import module 'no_such_pkg.mod' \(No module named 'no_such"):
        resolve_method("no_such_pkg.mod:Thing")
    with pytest.raises(StrategyError, match=rf"module '{MODULE}' has no 'Nothing'"):
        resolve_method(f"{MODULE}:Nothing")
    with pytest.raises(StrategyError, match="is not a subclass of continual.strategies.Strategy"):
        resolve_method(f"{MODULE}:test_registry_errors_are_one_line")


def test_registry_errors_are_one_line(registry):
    register_strategy("anchor", AnchorStrategy)
    register_strategy("anchor", AnchorStrategy)  # the same class again (a module imported twice): a no-op

    class Other(AnchorStrategy):
        pass

    with pytest.raises(StrategyError, match=rf"^method 'anchor' is already registered \({MODULE}:AnchorStrategy\)$"):
        register_strategy("anchor", Other)
    with pytest.raises(StrategyError, match=r"^method 'cnav' is already registered"):
        register_strategy("cnav", type("CNavStrategy", (Strategy,), {"name": "cnav"}))
    with pytest.raises(StrategyError, match=r"^cannot register <class 'dict'> as method 'x': not a subclass of"):
        register_strategy("x", dict)
    with pytest.raises(StrategyError, match="not a subclass of"):
        register_strategy("x", Strategy)
    with pytest.raises(StrategyError, match=r"^cannot register FinetuneStrategy as 'mine': its `name` is 'finetune'"):
        register_strategy("mine", FinetuneStrategy)
    with pytest.raises(StrategyError, match="must be lower_snake_case"):
        register_strategy("My-Method", type("Mine", (Strategy,), {"name": "My-Method"}))
    with pytest.raises(StrategyError, match=r"^unknown method 'nope' \(expected one of: finetune, .*, anchor\)$"):
        make_strategy("nope")
    assert register_strategy("decorated")(type("Decorated", (Strategy,), {"name": "decorated"})).name == "decorated"
    assert registry["decorated"].__name__ == "Decorated"


def test_a_subclass_overriding_a_renamed_private_hook_is_refused():
    with pytest.raises(StrategyError, match=r"overrides hooks that were renamed: _before_stage \(now prepare_stage\)"):
        type("Old", (Strategy,), {"name": "old", "_before_stage": lambda self, k, policy, data: None})


def _make_in_worker(paths: dict[str, str]) -> str:
    """Runs in a spawned process: nothing registered in the parent at run time is there until imported."""
    before = "anchor" in strategies.STRATEGIES
    import_strategies(paths)
    return f"{before} {make_strategy('anchor', coef=0.5)!r}"


def test_a_spawned_worker_imports_the_strategies_registered_in_the_parent(registry):
    register_strategy("anchor", AnchorStrategy)
    paths = worker_import_paths(["cnav", "anchor"])
    assert paths == {"anchor": f"{MODULE}:AnchorStrategy"}  # built-ins need nothing
    with mp.get_context("spawn").Pool(1) as pool:
        assert pool.apply(_make_in_worker, (paths,)) == "False AnchorStrategy(coef=0.5, seed=0)"

    def local():
        class Local(Strategy):
            name = "local"
        return Local

    register_strategy("local", local())
    with pytest.raises(StrategyError, match="'local' is defined inside a function .* worker processes cannot"):
        worker_import_paths(["local"])


def test_an_installed_entry_point_is_loaded_by_name(registry, tmp_path, monkeypatch):
    """A package that declares `[cnav_sapien.strategies] anchor2 = pkg:Class` is found without an import."""
    (tmp_path / "cnav_plugin_demo.py").write_text(
        "from continual.strategies import FinetuneStrategy\n\n\n"
        "class Anchor2(FinetuneStrategy):\n    name = 'anchor2'\n")
    info = tmp_path / "cnav_plugin_demo-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: cnav-plugin-demo\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[{ENTRY_POINT_GROUP}]\nanchor2 = cnav_plugin_demo:Anchor2\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "anchor2" in available_methods() and "anchor2" not in registry  # listed, loaded lazily
    assert type(make_strategy("anchor2")).__name__ == "Anchor2" and "anchor2" in registry
    (info / "entry_points.txt").write_text(f"[{ENTRY_POINT_GROUP}]\nbroken = cnav_plugin_demo2:Broken\n")
    with pytest.raises(StrategyError, match=r"cannot load method 'broken' from entry point 'cnav_plugin_demo2:Broken' "
                                            r"\(ModuleNotFoundError"):
        make_strategy("broken")
    sys.modules.pop("cnav_plugin_demo", None)


def test_registry_docstring_examples_run():
    import doctest

    result = doctest.testmod(strategies, optionflags=doctest.ELLIPSIS)
    assert result.attempted and not result.failed

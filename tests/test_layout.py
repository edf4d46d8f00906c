"""The package layout: the direction of imports and no import circles among the project's modules.

Every import of every module of `cnav_sapien`, `agents` and `continual` counts, at module level and inside
functions alike (`ast`, no import is executed), so a circle hidden by a function-level import still shows;
only imports under `if TYPE_CHECKING:` (annotations, never run) are left out.
Allowed directions: `continual -> agents -> cnav_sapien`; `cnav_sapien` is the simulator and knows of no
policy, `agents` (policies, their training and evaluation) knows of no continual learning.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("cnav_sapien", "agents", "continual")
KNOWN_CYCLES: set[frozenset[str]] = set()  # circles not broken yet, each the set of its modules: none left


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules() -> dict[str, Path]:
    return {module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def imported(name: str, path: Path, known: set[str]) -> set[str]:
    """The project modules `name` imports (`from pkg import mod` counts as `pkg.mod` when that is a module)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    tree = ast.parse(path.read_text(), str(path))
    type_only = {id(n) for block in ast.walk(tree) if isinstance(block, ast.If) and _is_type_checking(block.test)
                 for stmt in block.body for n in ast.walk(stmt)}
    out = set()
    for node in ast.walk(tree):
        if id(node) in type_only:
            continue
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                base_name = ".".join(base + ([node.module] if node.module else []))
            else:
                base_name = node.module or ""
            targets = [f"{base_name}.{a.name}" if f"{base_name}.{a.name}" in known else base_name for a in node.names]
        else:
            continue
        for target in targets:
            while target and target not in known:  # `import a.b.c` of a name inside a module: the module
                target = target.rpartition(".")[0]
            if target and target != name:
                out.add(target)
    return out


def import_graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    return {name: imported(name, path, known) for name, path in mods.items()}


def cycles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[frozenset[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(frozenset(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found




def test_the_graph_sees_function_level_imports():
    graph = import_graph()
    assert "cnav_sapien.geodesic" in graph["agents.evaluation.pictures"]  # inside `draw_episode_topdown`
    assert "agents.evaluation.records" in graph["agents.evaluation.api"]  # relative import


def test_no_import_cycle_among_the_project_modules():
    graph = import_graph()
    # a package's `__init__` importing its own submodules (re-exports) is no circle: drop those edges only
    graph = {m: {t for t in ts if not t.startswith(m + ".")} for m, ts in graph.items()}
    found = set(cycles(graph))
    new = sorted(sorted(c) for c in found - KNOWN_CYCLES)
    assert not new, f"import cycles: {new}"
    gone = sorted(sorted(c) for c in KNOWN_CYCLES - found)
    assert not gone, f"KNOWN_CYCLES lists cycles that no longer exist (remove them): {gone}"


def test_imports_go_one_way():
    for name, targets in import_graph().items():
        top = name.split(".")[0]
        if top == "cnav_sapien":
            bad = [t for t in targets if t.split(".")[0] in ("agents", "continual")]
        elif top == "agents":
            bad = [t for t in targets if t.split(".")[0] == "continual"]
        else:
            bad = []
        assert not bad, f"{name} imports {bad} (allowed: continual -> agents -> cnav_sapien)"


def test_continual_holds_no_evaluation_rollout_baseline_dagger_or_single_stage_module():
    names = {p.stem for p in (ROOT / "continual").rglob("*.py")} | {p.name for p in (ROOT / "continual").iterdir()}
    for banned in ("evaluate", "evaluation", "rollout", "baselines", "dagger", "single_stage", "stage_data"):
        assert banned not in names, f"continual/{banned} belongs in agents/"

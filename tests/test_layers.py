"""The packages' layers: no import cycle, and no module imports from a layer above its own.

Imports are read from the source (module-level and function-level alike; ``if TYPE_CHECKING:`` blocks are not
imports at run time). Layers of ``eval_libero`` (low to high): ``core``; ``sim``; the benchmark environments
(``benchmarks`` without the Push-T tools that train and record); ``policies``; ``methods`` (the method registry);
``run``; ``config`` (the YAML front end over the methods' defaults), ``reporting``, ``training``, the Push-T tools
and ``vla_eval`` (the vla-eval server and benchmark); ``cli``. ``sgac_vla`` (the library) imports nothing of
``eval_libero``.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("sgac_vla", "eval_libero")
TOOLS = ("train", "dataset", "demos", "expert", "policy")  # eval_libero.benchmarks.pusht.<tool>: training-level


def _modules() -> dict[str, Path]:
    out = {}
    for package in PACKAGES:
        for file in (REPO / package).rglob("*.py"):
            name = ".".join(file.relative_to(REPO).with_suffix("").parts)
            out[name.removesuffix(".__init__")] = file
    return out


def _imports(modules: dict[str, Path]) -> dict[str, set[str]]:
    def resolve(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = defaultdict(set)
    for name, file in modules.items():
        tree = ast.parse(file.read_text(encoding="utf-8"))
        typing_only = {
            id(sub)
            for node in ast.walk(tree)
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
            for sub in ast.walk(node)
        }
        for node in ast.walk(tree):
            if id(node) in typing_only:
                continue
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module, *(f"{node.module}.{alias.name}" for alias in node.names)]
            for target in targets:
                found = resolve(target)
                if found and found != name and not name.startswith(found + "."):
                    graph[name].add(found)
    return graph


def _layer(module: str) -> int:
    parts = module.split(".")
    if parts[0] == "sgac_vla":
        return -1
    if len(parts) == 1:
        return 0
    top = parts[1]
    if top == "benchmarks" and len(parts) > 3 and parts[2] == "pusht" and parts[3] in TOOLS:
        return 6
    return {
        "core": 0, "sim": 1, "benchmarks": 2, "constant_policy": 2, "policies": 3, "methods": 4, "run": 5, "config": 6,
        "reporting": 6, "training": 6, "vla_eval": 6, "cli": 7,
    }[top]


def test_no_import_cycle() -> None:
    graph = _imports(_modules())
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for module in list(graph):
        if module not in index:
            visit(module)
    assert cycles == []


def test_no_module_imports_from_a_layer_above_it() -> None:
    graph = _imports(_modules())
    upward = sorted(
        f"{a} -> {b}" for a, targets in graph.items() for b in targets
        if (a.startswith("sgac_vla") and b.startswith("eval_libero"))
        or (a.startswith("eval_libero") and b.startswith("eval_libero") and _layer(b) > _layer(a))
    )
    assert upward == []

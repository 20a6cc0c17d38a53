"""The engine's layers (docs/architecture.md): every import, lazy ones included, goes down; no module cycle."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

# What each layer may import besides itself (docs/architecture.md, "Import directions").
ALLOWED: dict[str, set[str]] = {
    "core": set(),
    "simulation": {"core"},
    "recon": {"core"},
    "neural": {"core"},
    "store": {"core", "simulation"},
    "scoring": {"core", "store"},
    "report": {"core", "store", "scoring"},
    "run": {"core", "simulation", "recon", "neural", "store", "scoring", "report"},
    "cli": {"core", "simulation", "recon", "neural", "store", "scoring", "report", "run"},
    # The plug-in folders: a method never reaches scoring, the store or the runner.
    "methods": {"core", "recon", "neural"},
    "datasets": {"core", "simulation", "store"},
    "metrics": {"core", "scoring"},
}
PLUGIN_FOLDERS = ("methods", "datasets", "metrics")


def module_name(root: Path, path: Path) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def modules(root: Path) -> dict[str, Path]:
    """Every engine and plug-in module under ``root`` by dotted name."""
    found = {module_name(root, p): p for p in sorted((root / "bench").rglob("*.py"))}
    for folder in PLUGIN_FOLDERS:
        found.update({f"{folder}.{p.stem}": p for p in sorted((root / folder).glob("*.py"))})
    return found


def imported(path: Path, known: set[str]) -> set[str]:
    """The ``bench`` modules ``path`` imports anywhere in the file (in functions, under TYPE_CHECKING, through
    ``importlib.import_module("bench...")``); ``from bench.x import y`` counts ``bench.x.y`` when it is a module."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names.update(f"{node.module}.{a.name}" for a in node.names if f"{node.module}.{a.name}" in known)
        elif (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str)):
            names.add(node.args[0].value)
    return {n for n in names if n == "bench" or n.startswith("bench.")}


def layer(module: str) -> str:
    parts = module.split(".")
    if parts[0] in PLUGIN_FOLDERS:
        return parts[0]
    if len(parts) == 1 or parts[1] in ("cli", "__main__"):
        return "cli"
    return parts[1]


def import_graph(root: Path) -> dict[str, set[str]]:
    found = modules(root)
    known = set(found)
    return {name: {m for m in imported(path, known) if m in known and m != name} for name, path in found.items()}


def forbidden_edges(graph: dict[str, set[str]]) -> list[str]:
    bad = []
    for source, targets in graph.items():
        for target in sorted(targets):
            a, b = layer(source), layer(target)
            if a not in ALLOWED:
                bad.append(f"{source}: layer {a!r} is not in docs/architecture.md")
            elif b != a and b not in ALLOWED[a]:
                bad.append(f"{source} imports {target}: {a} may import only {sorted(ALLOWED[a]) or 'nothing'}")
            elif b == a and a in PLUGIN_FOLDERS:
                bad.append(f"{source} imports {target}: plug-in files are loaded by path, not imported")
    return bad


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for nxt in sorted(graph.get(node, ())):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                top = stack.pop()
                on_stack.discard(top)
                component.append(top)
                if top == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def test_every_import_goes_down_the_layers():
    assert forbidden_edges(import_graph(ROOT)) == []


def test_no_module_import_cycle():
    assert cycles(import_graph(ROOT)) == []


def test_every_engine_module_belongs_to_a_documented_layer():
    layers = {layer(m) for m in modules(ROOT)}
    assert layers <= set(ALLOWED)
    text = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")
    assert all(f"`{name}`" in text for name in ALLOWED)


def _plant(root: Path, files: dict[str, str]) -> Path:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
    return root


@pytest.mark.parametrize("text", [
    "from bench.run.runner import run\n",
    "def later():\n    from bench.run import runner\n",
    "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from bench.run.runner import run\n",
    "import importlib\nrunner = importlib.import_module('bench.run.runner')\n",
])
def test_a_planted_upward_import_fails(tmp_path, text):
    root = _plant(tmp_path, {"bench/__init__.py": "", "bench/core/__init__.py": "", "bench/core/bad.py": text,
                             "bench/run/__init__.py": "", "bench/run/runner.py": "def run(): pass\n"})
    assert "bench.core.bad imports bench.run.runner: core may import only nothing" in forbidden_edges(import_graph(root))


def test_a_method_that_imports_the_scoring_fails(tmp_path):
    root = _plant(tmp_path, {"bench/__init__.py": "", "bench/scoring/__init__.py": "",
                             "bench/scoring/evaluation.py": "", "methods/peek.py": "from bench.scoring import evaluation\n"})
    assert any(line.startswith("methods.peek imports bench.scoring.evaluation") for line in
               forbidden_edges(import_graph(root)))


def test_a_planted_cycle_fails(tmp_path):
    root = _plant(tmp_path, {"bench/__init__.py": "", "bench/store/__init__.py": "",
                             "bench/store/a.py": "from bench.store import b\n",
                             "bench/store/b.py": "def f():\n    from bench.store.a import x\n"})
    assert cycles(import_graph(root)) == [["bench.store.a", "bench.store.b"]]

"""The package's layers: each sub-package imports only the layers below it, and no modules import each other in a
circle. Every import counts: module-level, inside functions and under ``if TYPE_CHECKING:``."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "dpfrl"
LAYERS = ("errors", "checks", "perf", "envs", "networks", "belief", "models", "training", "experiments")
"""Lowest first: the top-level modules ``errors.py`` and ``checks.py`` (the shared value checks), then the
sub-packages."""
TOP_LEVEL = {"__init__.py", "errors.py", "checks.py"}
COMPOSITION = ("runspec", "presets", "models")
"""The experiments modules that compose a run (the run spec, presets, named models); the tools (the CLI, the API,
run directories and the training run, sweep, report, plots, bench, ...) build on them, never the other way round."""


def _layer(module: str) -> int | None:
    parts = module.split(".")
    if parts[0] != "dpfrl" or len(parts) < 2:
        return None
    return LAYERS.index(parts[1]) if parts[1] in LAYERS else None


def _imports(path: Path) -> list[str]:
    tree = ast.parse(path.read_text())
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append(node.module)
            if node.module == "dpfrl":
                out.extend(f"dpfrl.{alias.name}" for alias in node.names)
        elif isinstance(node, ast.Import):
            out.extend(alias.name for alias in node.names)
    return [m for m in out if m == "dpfrl" or m.startswith("dpfrl.")]


def _modules():
    return sorted(p for p in PACKAGE.rglob("*.py") if p.parent != PACKAGE or p.name != "__init__.py")


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_module_imports_only_lower_layers(path: Path) -> None:
    rel = path.relative_to(PACKAGE)
    own = LAYERS.index(rel.stem if rel.parent == Path(".") else rel.parts[0])
    for module in _imports(path):
        layer = _layer(module)
        assert layer is not None, f"{rel} imports {module}, which is in no layer"
        assert layer <= own, f"{rel} (layer {LAYERS[own]}) imports {module} (layer {LAYERS[layer]}, above it)"


def test_every_module_is_in_a_layer() -> None:
    top = {p.name for p in PACKAGE.glob("*.py")}
    assert top == TOP_LEVEL, f"modules outside the layers: {sorted(top - TOP_LEVEL)}"
    packages = {p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert packages == {layer for layer in LAYERS if f"{layer}.py" not in TOP_LEVEL}


def test_composition_imports_no_experiments_tool() -> None:
    for name in COMPOSITION:
        for module in _imports(PACKAGE / "experiments" / f"{name}.py"):
            parts = module.split(".")
            if parts[:2] == ["dpfrl", "experiments"] and len(parts) > 2:
                assert parts[2] in COMPOSITION, f"experiments/{name}.py imports {module}, a tool built on it"


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def test_no_import_circles() -> None:
    """No two modules import each other, directly or through others: module-level, function-level and
    ``TYPE_CHECKING`` imports all count (a package's ``__init__`` importing its own modules is no circle)."""
    paths = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in paths.items():
        targets = set()
        for module in _imports(path):
            while module and module not in paths:
                module = module.rpartition(".")[0]
            if module and module != name and not name.startswith(module + "."):  # a package's __init__ is not a cycle
                targets.add(module)
        graph[name] = targets
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycle = [*stack[stack.index(nxt):], nxt]
                raise AssertionError("import circle: " + " -> ".join(cycle))
            if nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node)


def test_imports_under_type_checking_and_in_functions_count(tmp_path: Path) -> None:
    source = tmp_path / "module.py"
    source.write_text("from typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n    from dpfrl.models.cores import Core\n\n\n"
                      "def f():\n    import dpfrl.training.config\n")
    assert _imports(source) == ["dpfrl.models.cores", "dpfrl.training.config"]

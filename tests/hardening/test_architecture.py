"""The layer rules of docs/architecture.md, checked on the import graph of the source tree.

Every ``import`` and ``from ... import`` counts, also those inside functions: a function-level
import hides a dependency from a reader but not from this test.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.support import REPO

# A module may import modules of its own layer or of a lower one (docs/architecture.md).
LAYERS: tuple[tuple[str, ...], ...] = (
    ("fusionctl", "fusionctl.errors", "fusionctl.jsonsafe", "fusionctl.progress", "fusionctl.core"),
    ("fusionctl.config", "fusionctl.registry", "fusionctl.io", "fusionctl.robots", "fusionctl.rundir",
     "fusionctl.runinputs"),
    ("fusionctl.plugin", "fusionctl.estimators", "fusionctl.sim"),
    ("fusionctl_estimators", "fusionctl.testing", "fusionctl.plugin_scaffold"),
    ("fusionctl.stages", "fusionctl.report"),
    ("fusionctl.campaign",),
    ("fusionctl.bench", "fusionctl.cli", "fusionctl.__main__"),
)
# What core never touches: tables, files' formats, config, the terminal.
NOT_IN_CORE = ("polars", "pyarrow", "json", "tomllib", "tomli_w", "csv", "click", "jinja2", "matplotlib", "rerun")
SIZE_LIMIT_LINES = 620    # about 600
SIZE_EXEMPT = {"fusionctl/core/filters/ekf_compiled.py"}   # one file: numba's cache needs it


def _sources() -> dict[str, Path]:
    """module name -> file, for fusionctl and the built-in plugins."""
    out = {}
    for base, pattern in ((REPO, "fusionctl/**/*.py"), (REPO / "plugins", "fusionctl_estimators/**/*.py")):
        for path in base.glob(pattern):
            parts = path.relative_to(base).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


SOURCES = _sources()


def _imports(name: str, path: Path) -> set[str]:
    """Every module ``name`` imports (absolute names, third-party included)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            found.add(module)
            found.update(f"{module}.{alias.name}" for alias in node.names)
    return found


GRAPH = {name: {m for m in _imports(name, path) if m in SOURCES and m != name} for name, path in SOURCES.items()}


def layer_of(module: str) -> int:
    best, depth = -1, -1
    for level, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            inside = module == prefix or (prefix != "fusionctl" and module.startswith(prefix + "."))
            if inside and len(prefix) > depth:
                best, depth = level, len(prefix)
    assert best >= 0, f"{module} is in no layer of LAYERS: add it to docs/architecture.md and here"
    return best


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = 0
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def test_the_cycle_finder_finds_a_cycle_and_passes_a_chain():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []


def test_the_import_graph_has_no_cycles():
    assert _cycles(GRAPH) == []


def test_no_module_imports_a_higher_layer():
    upward = sorted(f"{a} (layer {layer_of(a)}) imports {b} (layer {layer_of(b)})"
                    for a, targets in GRAPH.items() for b in targets if layer_of(b) > layer_of(a))
    assert upward == []


def test_the_report_writers_never_import_a_stage():
    assert sorted(f"{a} imports {b}" for a, targets in GRAPH.items() if a.startswith("fusionctl.report")
                  for b in targets if b.startswith("fusionctl.stages")) == []


def test_core_is_array_maths_only():
    """No config, I/O, tables or JSON in core: of fusionctl only core itself and the error root."""
    bad = []
    for name, path in SOURCES.items():
        if not name.startswith("fusionctl.core"):
            continue
        for module in _imports(name, path):
            top = module.split(".")[0]
            if module.startswith("fusionctl."):
                if not (module.startswith("fusionctl.core") or module.startswith("fusionctl.errors")):
                    bad.append(f"{name} imports {module}")
            elif top in NOT_IN_CORE:
                bad.append(f"{name} imports {module}")
    assert bad == []


def test_the_built_in_estimators_use_only_the_public_plugin_surface():
    bad = sorted(f"{a} imports {b}" for a, path in SOURCES.items() if a.startswith("fusionctl_estimators")
                 for b in _imports(a, path)
                 if b.split(".")[0] == "fusionctl" and b != "fusionctl.plugin"
                 and not b.startswith("fusionctl.plugin."))
    assert bad == []


def test_no_module_is_over_the_size_limit():
    """About 600 lines: beyond that a module holds several ideas (docs/architecture.md)."""
    long = {}
    for path in SOURCES.values():
        rel = path.relative_to(REPO).as_posix()
        lines = len(path.read_text(encoding="utf-8").splitlines())
        if lines > SIZE_LIMIT_LINES and rel not in SIZE_EXEMPT:
            long[rel] = lines
    assert long == {}

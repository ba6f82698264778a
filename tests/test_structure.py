"""The shape of the code (issue 18): no import cycle between focusd's modules, and no function in
pipeline/ or daemon/ over 80 lines of code without the reason in its docstring."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = {"drivers": "focusd.drivers", "daemon": "focusd.daemon", "pipeline": "focusd.pipeline"}
MAX_CODE_LINES = 80


def _modules() -> dict[str, Path]:
    mods = {}
    for folder, package in PACKAGES.items():
        for path in (ROOT / folder).rglob("*.py"):
            parts = path.relative_to(ROOT / folder).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join((package, *parts))] = path
    return mods


def _imports(path: Path, modules: dict[str, Path]) -> set[str]:
    """Every focusd module ``path`` imports, at the top or inside a function."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("focusd"):
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names if a.name.startswith("focusd"))
    return {m for m in found if m in modules}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return found


def test_no_import_cycle():
    modules = _modules()
    graph = {name: _imports(path, modules) - {name} for name, path in modules.items()}
    assert _cycles(graph) == []


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def _long_functions(folder: str) -> list[str]:
    offenders = []
    for path in sorted((ROOT / folder).rglob("*.py")):
        text = path.read_text()
        lines = text.splitlines()
        for node in ast.walk(ast.parse(text)):
            if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            doc = ast.get_docstring(node) or ""
            skip: set[int] = set()
            first = node.body[0]
            if doc and isinstance(first, ast.Expr):
                skip = set(range(first.lineno, first.end_lineno + 1))
            code = [n for n in range(node.lineno, node.end_lineno + 1) if n not in skip
                    and lines[n - 1].strip() and not lines[n - 1].strip().startswith("#")]
            if len(code) > MAX_CODE_LINES and not re.search(r"\blong\b", doc, re.I):
                offenders.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} "
                                 f"({len(code)} lines)")
    return offenders


def test_no_long_function_without_a_reason():
    assert _long_functions("pipeline") + _long_functions("daemon") == []

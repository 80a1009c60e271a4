"""The layering ARCHITECTURE.md promises, enforced: the import-linter contracts in pyproject.toml (a package imports
only the layers below it, no cycles between sibling modules) and no import cycle between any two modules."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import grimp
import pytest
from importlinter import cli

ROOT = Path(__file__).resolve().parents[1]


def test_import_contracts_are_kept(monkeypatch):
    monkeypatch.chdir(ROOT)
    assert cli.lint_imports(config_filename=str(ROOT / "pyproject.toml"), no_cache=True) == cli.EXIT_STATUS_SUCCESS


def _cycles(adj: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []
    for root in sorted(adj):
        if root in index:
            continue
        work = [(root, iter(sorted(adj[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(adj.get(w, ())))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_module_import_cycles():
    graph = grimp.build_graph("cellsight")
    adj = {m: set(graph.find_modules_directly_imported_by(m)) for m in graph.modules}
    assert _cycles(adj) == []


def _lint_copy(tmp_path: Path, stray: str | None, layer: str) -> int:
    """lint-imports on a copy of the package, with ``stray`` appended to ``layer/__init__.py``."""
    src = ROOT / "src" / "cellsight"
    shutil.copytree(src, tmp_path / "cellsight", ignore=shutil.ignore_patterns("*.onnx", "__pycache__"))
    if stray:
        target = tmp_path / "cellsight" / layer / "__init__.py"
        target.write_text(target.read_text() + stray)
    cfg = tmp_path / "contracts.toml"
    cfg.write_text("[tool.importlinter]" + (ROOT / "pyproject.toml").read_text().split("[tool.importlinter]", 1)[1])
    saved = {k: v for k, v in sys.modules.items() if k == "cellsight" or k.startswith("cellsight.")}
    sys.path.insert(0, str(tmp_path))
    try:
        for k in saved:
            del sys.modules[k]
        return cli.lint_imports(config_filename=str(cfg), no_cache=True)
    finally:
        sys.path.remove(str(tmp_path))
        for k in [k for k in sys.modules if k == "cellsight" or k.startswith("cellsight.")]:
            del sys.modules[k]
        sys.modules.update(saved)


@pytest.mark.parametrize("layer, stray", [(None, None), ("cells", "from cellsight.sim import render  # noqa\n"),
                                          ("core", "from cellsight.io import coco  # noqa\n"),
                                          ("segment", "from cellsight.calib import points  # noqa\n")])
def test_contract_catches_a_stray_import(tmp_path, layer, stray):
    """The contracts are not vacuous: the unchanged copy passes, a copy with one forbidden import fails."""
    want = cli.EXIT_STATUS_SUCCESS if stray is None else cli.EXIT_STATUS_ERROR
    assert _lint_copy(tmp_path, stray, layer or "core") == want


#: Functions may hold at most this many lines (def to last line); the compiled per-pixel kernels are exempt (a Numba
#: kernel is one loop nest by design).
MAX_FUNCTION_LINES = 80
EXEMPT = {"sim/_kernels.py"}


def test_no_function_over_80_lines():
    import ast

    src = ROOT / "src" / "cellsight"
    long = []
    for p in sorted(src.rglob("*.py")):
        if p.relative_to(src).as_posix() in EXEMPT:
            continue
        for node in ast.walk(ast.parse(p.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{p.relative_to(src)}:{node.lineno} {node.name} ({n} lines)")
    assert long == []

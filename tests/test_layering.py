"""Dependencies point down: the numerical core, the drivers and the simulator import nothing
of the application (``app`` outside ``app.core``); the core imports neither the drivers nor
the simulator. Every import statement counts, also those under ``if TYPE_CHECKING``."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
LOWER = ("app/core", "drivers", "sitl")


def _imports(path: Path) -> list[str]:
    out: list[str] = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append(node.module)
            if node.module == "app":
                out += [f"app.{a.name}" for a in node.names]
    return out


def _files(layer: str) -> list[Path]:
    return sorted((ROOT / layer).rglob("*.py"))


@pytest.mark.parametrize("layer", LOWER)
def test_lower_layers_import_nothing_of_the_application(layer: str) -> None:
    bad = [
        f"{p.relative_to(ROOT)} imports {m}"
        for p in _files(layer)
        for m in _imports(p)
        if (m == "app" or m.startswith("app.")) and not (m == "app.core" or m.startswith("app.core."))
    ]
    assert not bad, "\n".join(bad)


def test_the_core_imports_neither_drivers_nor_the_simulator() -> None:
    bad = [
        f"{p.relative_to(ROOT)} imports {m}"
        for p in _files("app/core")
        for m in _imports(p)
        if m.split(".")[0] in ("drivers", "sitl")
    ]
    assert not bad, "\n".join(bad)


def test_the_scan_sees_an_application_import(tmp_path: Path) -> None:
    """The check itself: an application import is found, also under TYPE_CHECKING."""
    f = tmp_path / "m.py"
    f.write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from app.settings import Settings\n")
    assert "app.settings" in _imports(f)


#: A function longer than this (lines, with its docstring) is long; at most LONG_ALLOWED of them
#: outside numba kernels (a kernel is one loop nest that numba compiles whole: splitting it costs
#: a call per pixel or per step).
LONG_LINES, LONG_ALLOWED = 60, 10


def _long_functions() -> tuple[list[str], list[str]]:
    """(long functions, long numba kernels) in app, drivers and sitl, as ``path:name (lines)``."""
    long, kernels = [], []
    for layer in ("app", "drivers", "sitl"):
        for p in _files(layer):
            for node in ast.walk(ast.parse(p.read_text(), str(p))):
                if not isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    continue
                lines = (node.end_lineno or node.lineno) - node.lineno + 1
                if lines <= LONG_LINES:
                    continue
                jit = any("jit" in ast.unparse(d) for d in node.decorator_list)
                (kernels if jit else long).append(f"{p.relative_to(ROOT)}:{node.name} ({lines})")
    return long, kernels


def test_few_long_functions() -> None:
    long, kernels = _long_functions()
    assert len(long) <= LONG_ALLOWED, "\n".join(long)
    assert len(kernels) <= 3, kernels  # condense, _render_kernel, advance_kernel


def test_no_long_class_outside_the_core() -> None:
    long = [
        f"{p.relative_to(ROOT)}:{node.name} ({(node.end_lineno or 0) - node.lineno + 1})"
        for layer in ("app", "drivers", "sitl")
        for p in _files(layer)
        if "app/core" not in str(p.relative_to(ROOT))
        for node in ast.walk(ast.parse(p.read_text(), str(p)))
        if isinstance(node, ast.ClassDef) and (node.end_lineno or 0) - node.lineno + 1 > 400
    ]
    assert not long, long

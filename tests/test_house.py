"""The house's shape rules outside the tests, kept true here: no class over 300 lines, no function with more than 8
parameters (besides ``self``/``cls``: group what travels together in a frozen dataclass), and no ``mode: str``
parameter (a colour mode is a ``ColourMode``, a store's access mode an ``AccessMode``, a zenoh mode a ``ZenohMode``);
in ``tiles/``, a surface's name as a string only in a module's name tables (``Surface`` everywhere else)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("parkingtwin", "tiles", "service", "deploy", "benchmarks")
MAX_CLASS_LINES, MAX_PARAMETERS = 300, 8


def _parameters(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> list[ast.arg]:
    a = fn.args
    named = a.posonlyargs + a.args + a.kwonlyargs
    return named[1:] if named and named[0].arg in ("self", "cls") else named


def house_findings(folder: Path) -> list[str]:
    """Every class over the line limit, function over the parameter limit and ``mode: str`` under ``folder``."""
    out = []
    for path in sorted(folder.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            where = f"{path.relative_to(folder.parent)}:{node.lineno}" if hasattr(node, "lineno") else ""
            if isinstance(node, ast.ClassDef) and node.end_lineno - node.lineno + 1 > MAX_CLASS_LINES:
                out.append(f"{where} class {node.name}: {node.end_lineno - node.lineno + 1} lines")
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                params = _parameters(node)
                if len(params) > MAX_PARAMETERS:
                    out.append(f"{where} {node.name}: {len(params)} parameters")
                out += [f"{where} {node.name}: mode: str" for p in params if p.arg == "mode"
                        and isinstance(p.annotation, ast.Name) and p.annotation.id == "str"]
    return out


SURFACE_NAMES = {"floor", "wall", "walls", "ceiling"}


def surface_literals(folder: Path) -> list[str]:
    """Every surface name written as a string under ``folder`` outside a module-level assignment (a name table:
    the zarr arrays, the GLB parts)."""
    out = []
    for path in sorted(folder.rglob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        tables = {id(n) for top in tree.body if isinstance(top, (ast.Assign, ast.AnnAssign)) for n in ast.walk(top)}
        out += [f"{path.relative_to(folder.parent)}:{n.lineno} {n.value!r}" for n in ast.walk(tree)
                if isinstance(n, ast.Constant) and n.value in SURFACE_NAMES and id(n) not in tables]
    return out


def test_surfaces_are_named_by_the_enum():
    found = surface_literals(ROOT / "tiles")
    assert not found, "\n".join(found)


def test_the_house_keeps_its_shape():
    found = [f for d in FOLDERS if (ROOT / d).is_dir() for f in house_findings(ROOT / d)]
    assert not found, "\n".join(found)


def test_the_check_sees_each_breach(tmp_path):
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "m.py").write_text("class Big:\n" + "    x = 1\n" * MAX_CLASS_LINES
                              + "def many(self, a, b, c, d, e, f, g, h, i):\n    pass\n"
                              + "def fine(self, a, b, c, d, e, f, g, h):\n    pass\n"
                              + "def colour(rgb, mode: str = 'C'):\n    pass\n")
    found = house_findings(pkg)
    assert len(found) == 3 and any("class Big" in f for f in found) and any("many: 9" in f for f in found)
    assert any("colour: mode: str" in f for f in found)
    (pkg / "s.py").write_text('NAMES = {1: "floor"}\n\n\ndef part():\n    return "walls"\n')
    assert surface_literals(pkg) == ["pkg/s.py:5 'walls'"]

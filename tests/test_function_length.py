"""No function over 60 lines outside the tests (the house rule; split by step, as the long ones were)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LIMIT = 60


def long_functions(folder: Path, limit: int = LIMIT) -> list[str]:
    out = []
    for path in sorted(folder.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > limit:
                    out.append(f"{path}:{node.lineno} {node.name} ({n} lines)")
    return out


def test_no_function_over_60_lines():
    found = [f for d in ("parkingtwin", "tiles", "service", "benchmarks") for f in long_functions(ROOT / d)]
    assert not found, "\n".join(found)


def test_the_check_sees_a_long_function(tmp_path):
    (tmp_path / "m.py").write_text("def f():\n" + "    x = 1\n" * LIMIT + "    return x\n")
    assert long_functions(tmp_path) and not long_functions(tmp_path, LIMIT + 2)

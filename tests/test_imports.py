"""The import direction, read from the source (no installation): service -> tiles -> core, never back, and no
relative import that climbs out of its top-level folder (only setuptools' package-dir remap could resolve it)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = {"parkingtwin": "parkingtwin", "tiles": "parkingtwin.tiles", "service": "parkingtwin.service"}
EDGE = {"parkingtwin/cli.py"}  # the application's edge: the one core module that reaches into tiles and service


def _imports(path: Path, package: str) -> list[tuple[int, str, int]]:
    """(line, absolute module, relative level) of every import in ``path`` (inside functions too)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name, 0) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                out.append((node.lineno, ".".join(base + ([node.module] if node.module else [])), node.level))
            else:
                out.append((node.lineno, node.module or "", 0))
    return out


def _modules():
    for folder, package in FOLDERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT / folder)
            pkg = ".".join([package, *rel.parent.parts]) if rel.parent.parts else package
            yield folder, path, pkg


def _faults(root: Path, folder: str, path: Path, pkg: str) -> list[str]:
    name = str(path.relative_to(root))
    depth_in_folder = len(path.relative_to(root / folder).parts) - 1
    faults = []
    for line, module, level in _imports(path, pkg):
        if level > depth_in_folder + 1:
            faults.append(f"{name}:{line}: relative import climbs out of {folder}/ (write it absolute)")
        if folder == "parkingtwin" and name not in EDGE and module.startswith(("parkingtwin.tiles",
                                                                                "parkingtwin.service")):
            faults.append(f"{name}:{line}: the core imports {module}")
        if folder == "tiles" and module.startswith("parkingtwin.service"):
            faults.append(f"{name}:{line}: tiles imports {module}")
    return faults


def test_imports_run_one_way_and_cross_folders_absolutely():
    faults = [f for folder, path, pkg in _modules() for f in _faults(ROOT, folder, path, pkg)]
    assert not faults, "\n".join(faults)


@pytest.mark.parametrize("source, line", [
    ("tiles/fuser.py", "from ..binning import bin_frame"),
    ("parkingtwin/fusion.py", "from parkingtwin.tiles.store import TileStore"),
    ("parkingtwin/osm/reader.py", "    from parkingtwin.service import keys"),
    ("tiles/store.py", "from parkingtwin.service.keys import Keys"),
])
def test_the_check_finds_each_kind_of_fault(tmp_path, source, line):
    """Each kind of fault, written into a copy of the layout, is found (and its harmless twin is not)."""
    folder = source.split("/")[0]
    path = tmp_path / source
    path.parent.mkdir(parents=True)
    parts = Path(source).relative_to(folder).parent.parts
    pkg = ".".join([FOLDERS[folder], *parts])
    code = f"def f():\n{line}\n" if line.startswith(" ") else line + "\n"
    path.write_text(code)
    assert _faults(tmp_path, folder, path, pkg)
    path.write_text("from parkingtwin.errors import InputError\nfrom .grid import TileGrid\n")
    assert not _faults(tmp_path, folder, path, pkg)

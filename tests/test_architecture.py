"""docs/ARCHITECTURE.md stays the architecture of record: it names every module of the three packages, and every
path it names exists."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "ARCHITECTURE.md"


def _named() -> set[str]:
    return set(re.findall(r"`((?:parkingtwin|tiles|service|deploy|tests|benchmarks|docs)/[\w/.*-]+)`", DOC.read_text()))


def test_every_module_is_named():
    modules = {str(p.relative_to(ROOT)) for top in ("parkingtwin", "tiles", "service")
               for p in (ROOT / top).rglob("*.py")}
    missing = sorted(modules - _named())
    assert not missing, f"docs/ARCHITECTURE.md does not name: {missing}"


def test_every_path_named_exists():
    gone = sorted(p for p in _named() if not any(ROOT.glob(p)))
    assert not gone, f"docs/ARCHITECTURE.md names paths that do not exist: {gone}"

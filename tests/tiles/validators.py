"""The validators the tileset tests run: the Khronos glTF-Validator (npm, as install.sh installs it) on GLBs, and
CesiumGS's 3d-tiles-validator (``../shared/tools/validate-3dtiles``, built once per machine into a cache outside the
checkout) on tilesets; and the one limitation of theirs the tests allow."""

from __future__ import annotations

import fcntl
import json
import os
import subprocess
from pathlib import Path

from parkingtwin.web import web_module

__all__ = ["KTX2_UNLISTED", "TILES_VALIDATOR", "gltf_findings", "validate", "validate_3dtiles"]

VALIDATOR_JS = web_module("gltf-validator", "package.json")
VALIDATOR = Path(__file__).with_name("validate_gltf.cjs")
ROOT = Path(__file__).resolve().parents[2]
TILES_VALIDATOR = Path(os.environ.get("PARKINGTWIN_3DTILES_VALIDATOR",
                                      ROOT.parent / "shared" / "tools" / "validate-3dtiles"))
# The glTF-Validator (2.0.0-dev.3.10) does not list image/ktx2 among image types (KHR_texture_basisu is newer than its
# list): on a KTX2 image it says these two and nothing else; the 3d-tiles-validator checks the KTX2 files themselves.
KTX2_UNLISTED = {"VALUE_NOT_IN_LIST", "IMAGE_UNRECOGNIZED_FORMAT"}


def validate(paths: list[Path]) -> list[dict]:
    """The Khronos glTF-Validator's verdict on each GLB: errors, warnings, the count of each issue code."""
    assert VALIDATOR_JS, "npm's gltf-validator is needed (./install.sh installs it)"
    out = subprocess.run(["node", str(VALIDATOR), *map(str, paths)], capture_output=True, text=True, timeout=600,
                         env={**os.environ, "NODE_PATH": str(VALIDATOR_JS.parent)}, check=True).stdout
    return [json.loads(line) for line in out.splitlines()]


def gltf_findings(paths: list[Path], ktx2: bool) -> list[dict]:
    """The glTF-Validator's reports on ``paths`` that find anything: an error, a warning or a buffer view without
    its target; with ``ktx2``, its :data:`KTX2_UNLISTED` warnings on image/ktx2 are not findings."""
    bad = []
    for r in validate(paths):
        codes = {k: v for k, v in r["codes"].items() if not (ktx2 and k in KTX2_UNLISTED)}
        if r["errors"] or (r["warnings"] and not ktx2) or set(codes) & {"BUFFER_VIEW_TARGET_MISSING"} or (
                ktx2 and any(not m.startswith(tuple(KTX2_UNLISTED)) for m in r["messages"])):
            bad.append(r)
    return bad


def _leaves(issues: list[dict]) -> list[dict]:
    """The findings at the bottom of the report's cause chains (a tile's content warning says which GLB; its causes
    say what)."""
    out = []
    for i in issues or []:
        out += _leaves(i["causes"]) if i.get("causes") else [i]
    return out


def _ktx2_unlisted(issue: dict) -> bool:
    """One of the embedded glTF-Validator's :data:`KTX2_UNLISTED` warnings on an image/ktx2 image."""
    m = str(issue.get("message", ""))
    return issue.get("severity") == "WARNING" and (m.startswith("Invalid value 'image/ktx2'")
                                                   or m == "Image format not recognized.")


def validate_3dtiles(tileset: Path) -> dict:
    """CesiumGS's 3d-tiles-validator on ``tileset``: its errors and warnings, those not a documented limitation of
    the validator (:data:`KTX2_UNLISTED`, from the glTF-Validator it embeds) under ``found`` with their messages.
    The first call on a machine builds it (npm); a lock keeps two test processes from building it at once."""
    assert TILES_VALIDATOR.exists(), f"{TILES_VALIDATOR} is needed (set PARKINGTWIN_3DTILES_VALIDATOR)"
    report = tileset.parent / "validation.json"
    lock = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "parkingtwin-3dtv.lock"
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        run = subprocess.run([str(TILES_VALIDATOR), str(tileset), str(report)], capture_output=True, text=True,
                             timeout=900, check=False)
    assert report.exists(), f"the 3d-tiles-validator wrote no report: {(run.stdout + run.stderr)[-600:]}"
    leaves = _leaves(json.loads(report.read_text()).get("issues", []))
    found = [f"{i['severity']} {i['type']}: {i['message']}" for i in leaves
             if i.get("severity") in ("ERROR", "WARNING") and not _ktx2_unlisted(i)]
    return {"errors": sum(i.get("severity") == "ERROR" for i in leaves),
            "warnings": sum(i.get("severity") == "WARNING" for i in leaves),
            "ktx2_unlisted": sum(map(_ktx2_unlisted, leaves)), "found": found}

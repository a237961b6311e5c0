"""The README's reference tables against the code they describe: reject and drop reasons, the zenoh key space, the
message schemas and the frame message's fields. A code added or renamed without the README fails here."""

from __future__ import annotations

import re
from pathlib import Path

import msgpack
import numpy as np

from parkingtwin.camera import Intrinsics
from parkingtwin.service import messages
from parkingtwin.service.inbox import Refusal
from parkingtwin.service.keys import Keys
from parkingtwin.service.messages import FrameHeader, Reason, encode_frame
from parkingtwin.service.trajectories import TRAJECTORIES_SCHEMA

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()


def _between(start: str, end: str) -> str:
    a = README.index(start)
    return README[a: README.index(end, a)]


def test_every_reject_reason_is_listed_and_nothing_else():
    listed = set(re.findall(r"`([a-z_]+)`", _between("A bad message is counted under its reason",
                                                     "the last reject's message")))
    assert listed == {r.value for r in Reason}


def test_every_drop_reason_is_named():
    for r in Refusal:
        assert f"`{r.value}`" in README, r


def test_the_key_table_is_the_key_space():
    table = _between("| key | who | what |", "\n\n")
    rows = set(re.findall(r"^\| `(parkingtwin/[^`]+)`", table, re.M))
    k = Keys("<site>", "<floor>")
    code = {k.frames("<robot>"), k.tile("<i>_<j>"), k.manifest, k.occupancy, k.reset("<i>_<j>"),
            k.status("<worker>"), k.owner("<i>of<n>", "<worker>"), k.trajectories, k.handoff("<worker>", "<robot>"),
            k.acks("<robot>")}
    assert rows == code


def test_every_schema_is_named():
    for name in ("FRAME_SCHEMA", "TILE_SCHEMA", "MANIFEST_SCHEMA", "STATUS_SCHEMA", "OCCUPANCY_SCHEMA"):
        assert f"`{getattr(messages, name)}`" in README, name
    assert f"`{TRAJECTORIES_SCHEMA}`" in README


def test_the_frame_table_has_every_field_the_robot_sends():
    table = _between("`parkingtwin.frame/1` (robot -> worker):", "Codecs by measured decode cost")
    listed = {f for row in re.findall(r"^\| (`[^|]+`) \|", table, re.M) for f in re.findall(r"`([a-z_A-Z]+)`", row)}
    K = Intrinsics(50.0, 50.0, 15.5, 11.5, 32, 24)
    msg = msgpack.unpackb(encode_frame(FrameHeader("s", "f", "r", 0), np.eye(4), K, np.zeros((24, 32, 3), np.uint8),
                                       np.zeros((24, 32), np.uint16), exposure_ev=0.0))
    optional = {"map_sha256", "map_level"}  # sent only where the robot knows its map
    assert listed == set(msg) - optional


def test_the_readme_figures_are_measured_in_results():
    """Every distinctive figure the README quotes (a decimal, or three digits and more, with a unit) is one
    benchmarks/RESULTS.md records, where its command and machine are."""
    results = (Path(__file__).resolve().parents[1] / "benchmarks" / "RESULTS.md").read_text()
    figures = set(re.findall(r"\b(\d+\.\d+|\d{3,}|\d{1,3}(?:,\d{3})+)(?= ?(?:s|ms|dB|MB|GB|kB|frames/s|%|x|min)\b)",
                             README))
    assert figures and not {f for f in figures if f not in results}


def test_every_results_section_named_exists():
    """A reference to ``benchmarks/RESULTS.md``, "Section" (in the README, the architecture or the code) names a
    section that is there."""
    root = Path(__file__).resolve().parents[1]
    results = (root / "benchmarks" / "RESULTS.md").read_text()
    sections = set(re.findall(r"^##+ (.+)$", results, re.M))
    texts = [README, (root / "docs" / "ARCHITECTURE.md").read_text()]
    texts += [p.read_text() for top in ("parkingtwin", "tiles", "service") for p in (root / top).rglob("*.py")]
    named = {" ".join(m.split()) for t in texts for m in re.findall(r"RESULTS\.md`{0,2},\s+\"([^\"]+)\"", t)}
    assert named and not named - sections, sorted(named - sections)

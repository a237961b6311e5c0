"""Property: whatever is done to a real-shaped map, `parkingtwin geometry` exits 0 with a usable store or exits 2
with one line naming the map. Never a traceback, never a hang."""

import copy
import json
import random
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from parkingtwin.cli import main
from parkingtwin.tiles.store import TileStore
from tests.osm.maps import lanelet2_lot, osm_lot_without_floor, vmb_lot

_BASES = {}


def _base(name: str) -> ET.ElementTree:
    if name not in _BASES:
        d = Path(tempfile.mkdtemp(prefix="fuzzbase"))
        path = {"lanelet2": lambda: lanelet2_lot(d / "m.osm", rows=2, per_row=6)[0],
                "vmb": lambda: vmb_lot(d / "m.osm", rows=2, per_row=4)[0],
                "osm": lambda: osm_lot_without_floor(d / "m.osm", per_row=6)[0]}[name]()
        _BASES[name] = ET.parse(path)
    return copy.deepcopy(_BASES[name])


def _pick(root: ET.Element, tag: str, rng: random.Random) -> ET.Element | None:
    items = list(root.iter(tag))
    return rng.choice(items) if items else None


def _reverse(way: ET.Element) -> None:
    nds = list(way.iter("nd"))
    for nd in nds:
        way.remove(nd)
    for k, nd in enumerate(reversed(nds)):
        way.insert(k, nd)


def _open_ring(way: ET.Element) -> None:
    nds = list(way.iter("nd"))
    if nds:
        way.remove(nds[-1])


def _collapse(way: ET.Element) -> None:
    nds = list(way.iter("nd"))
    for nd in nds:
        nd.set("ref", nds[0].get("ref"))


def _duplicate(root: ET.Element, way: ET.Element, rng: random.Random) -> None:
    twin = copy.deepcopy(way)
    for nd in twin.iter("nd"):
        nd.set("ref", rng.choice(list(root.iter("node"))).get("id"))
    root.append(twin)


def _bad_coordinate(node: ET.Element, rng: random.Random) -> None:
    key = rng.choice(["lat", "lon"])
    value = rng.choice(["nan", "inf", "", "north", "1e400", "-91"])
    node.set(key, value)
    for t in node.iter("tag"):
        if t.get("k") in ("local_x", "local_y"):
            t.set("v", value)


def _tag(way: ET.Element, k: str, choices: list[str], rng: random.Random) -> None:
    ET.SubElement(way, "tag", {"k": k, "v": rng.choice(choices)})


def _mixed_tags(way: ET.Element, rng: random.Random) -> None:
    k, v = rng.choice([("amenity", "parking_space"), ("sType", "1002"), ("indoor", "wall"), ("subtype", "Floors"),
                       ("type", "parking_lot"), ("amenity", "parking"), ("type", "parking_space")])
    ET.SubElement(way, "tag", {"k": k, "v": v})


# op -> (the element it needs: node, way or relation; what it does to it)
_OPS = {
    "drop_node": ("node", lambda root, e, rng: root.remove(e)),
    "drop_way": ("way", lambda root, e, rng: root.remove(e)),
    "reverse_way": ("way", lambda root, e, rng: _reverse(e)),
    "open_ring": ("way", lambda root, e, rng: _open_ring(e)),
    "collapse_way": ("way", lambda root, e, rng: _collapse(e)),
    "duplicate_id": ("way", _duplicate),
    "empty_relation": ("relation", lambda root, e, rng: [e.remove(m) for m in list(e.iter("member"))]),
    "dangling_member": ("relation", lambda root, e, rng: [m.set("ref", "987654321") for m in e.iter("member")]),
    "bad_coordinate": ("node", lambda root, e, rng: _bad_coordinate(e, rng)),
    "drop_local": ("node", lambda root, e, rng: [e.remove(t) for t in list(e.iter("tag")) if t.get("k") == "local_x"]),
    "mixed_tags": ("way", lambda root, e, rng: _mixed_tags(e, rng)),
    "bad_width": ("way", lambda root, e, rng: _tag(e, "width", ["abc", "-2", "nan", "0", "1e400", "2,5"], rng)),
    "bad_level": ("way", lambda root, e, rng: _tag(e, "level", ["0-99999999999", "a;b", "-", ";;", "1e309", "0--3"],
                                                    rng)),
    "far_node": ("node", lambda root, e, rng: _far_node(e, rng)),
}


def _far_node(e: ET.Element, rng: random.Random) -> None:
    """The node moved half a degree of latitude (about 55 km), when its latitude is still a number."""
    try:
        lat = float(e.get("lat", ""))
    except ValueError:
        return  # an earlier bad_coordinate left text there: nothing to move
    e.set("lat", str(lat + rng.choice([0.5, -0.5])))


def _mutate(root: ET.Element, op: str, rng: random.Random) -> None:
    picked = {tag: _pick(root, tag, rng) for tag in ("node", "way", "relation")}
    tag, do = _OPS[op]
    if picked[tag] is not None:
        do(root, picked[tag], rng)


OPS = list(_OPS)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(base=st.sampled_from(["lanelet2", "vmb", "osm"]), ops=st.lists(st.sampled_from(OPS), min_size=1, max_size=6),
       seed=st.integers(0, 2**32 - 1))
@pytest.mark.timeout(600)
def test_mutated_maps_exit_0_or_2(base, ops, seed, capsys):
    rng = random.Random(seed)
    tree = _base(base)
    for op in ops:
        _mutate(tree.getroot(), op, rng)
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "map.osm"
        tree.write(path)
        capsys.readouterr()
        code = main(["geometry", str(path), "--out", str(Path(d) / "s.zarr"), "--json"])
        out, err = capsys.readouterr()
        assert code in (0, 2), (ops, code)
        errors = [line for line in err.splitlines() if not line.startswith("warning: ")]
        if code == 2:
            assert len(errors) == 1 and errors[0].startswith("parkingtwin: error: ") and str(path) in errors[0] or \
                "--" in errors[0], (ops, err)
        else:
            assert errors == [], (ops, err)
            summary = json.loads(out)
            assert len(TileStore.open(Path(d) / "s.zarr").spaces()) == summary["parking_spaces"]

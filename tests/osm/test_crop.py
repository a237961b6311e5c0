"""Town-scale maps with a car park inside, spaces outside relations, a floor a map does not draw: the plan is the
lot's own (maps written by the tests, tests/osm/maps.py)."""

import json
import warnings
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from parkingtwin.cli import main
from parkingtwin.errors import MapError
from parkingtwin.osm import read_floorplan
from parkingtwin.osm.units import enu_to_geodetic
from parkingtwin.params import MapParams
from tests.osm.maps import OsmDoc, lanelet2_lot

THETA = 23.0  # the lot's drawing angle (lanelet2_lot's default)


def _quiet(path, params=None):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return read_floorplan(path, params)


def _add(path, build) -> dict:
    """Elements drawn by ``build(doc)`` (metres, the lot's frame) appended to the map at ``path``."""
    tree = ET.parse(path)
    doc = OsmDoc("lanelet2", theta_deg=THETA)
    doc.next_id = 900_000
    out = build(doc)
    tree.getroot().extend(doc.nodes + doc.ways + doc.relations)
    tree.write(path)
    return out


def _street(doc: OsmDoc, x0: float, x1: float, y: float) -> None:
    """A lanelet of a street along x (its bounds only)."""
    xs = np.linspace(x0, x1, 12)
    left = doc.way([doc.node(x, y + 1.6) for x in xs], type="line_thin", subtype="solid")
    right = doc.way([doc.node(x, y - 1.6) for x in xs], type="line_thin", subtype="solid")
    doc.relation([("way", left, "left"), ("way", right, "right")], type="lanelet", subtype="road")


def _extent(plan) -> float:
    b = plan.floor.bounds
    return max(b[2] - b[0], b[3] - b[1])


def test_spaces_outside_relations_are_read(tmp_path):
    """A Lanelet2 garage's spaces in relations and two closed amenity=parking_space ways in none: all read."""
    path, truth = lanelet2_lot(tmp_path / "garage.osm", rows=2, per_row=6, walls=True)
    ids = _add(path, lambda d: [d.way((c := d.rect(x, 40.0, 2.6, 5.0)) + c[:1], amenity="parking_space")
                                for x in (1.0, 3.6)])
    plan = _quiet(path)
    assert plan.profile == "lanelet2"
    assert len(plan.spaces) == truth.spaces + 2
    assert {f"w{i}" for i in ids} <= {s.id for s in plan.spaces}


def test_a_space_the_scheme_cannot_read_is_listed(tmp_path, capsys):
    """Tags another scheme reads as a space (Autoware's type=parking_space) under --profile lanelet2: dropped,
    named with the tag, never silently left out."""
    path, truth = lanelet2_lot(tmp_path / "garage.osm", rows=2, per_row=6)
    (wid,) = _add(path, lambda d: [d.way([d.node(5, 40), d.node(5, 45)], type="parking_space", width="2.5")])
    assert main(["geometry", str(path), "--profile", "lanelet2", "--out", str(tmp_path / "s.zarr"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["parking_spaces"] == truth.spaces
    assert f"w{wid}" in summary["dropped"]["parking_space"]
    assert "type=parking_space" in summary["dropped_why"][f"w{wid}"]


def test_fallback_floor_is_the_lots_not_its_lanes(tmp_path):
    """No floor or boundary, lanelets running 250 m out of the garage: the floor is the garage's box, its lanes
    counted only an aisle beyond it."""
    path, _ = lanelet2_lot(tmp_path / "garage.osm", rows=4, per_row=12, walls=True)
    _add(path, lambda d: _street(d, 20.0, 270.0, 14.75))
    plan = _quiet(path)
    walls = plan.solid.bounds
    span = max(walls[2] - walls[0], walls[3] - walls[1])
    assert _extent(plan) <= span + 2 * MapParams().lane_reach_m + 1.0
    assert plan.floor.area < 1.5 * (walls[2] - walls[0]) * (walls[3] - walls[1])


def _town(tmp_path):
    """A 40-space lot inside a town: a street 3.3 km long, a building wall 3.1 km away, a 3-space lay-by 1.2 km
    away. Returns the path and the lot's lon/lat box."""
    path, truth = lanelet2_lot(tmp_path / "town.osm", rows=2, per_row=20, walls=False)

    def town(d: OsmDoc) -> None:
        _street(d, -300.0, 3000.0, -8.0)
        d.way((c := d.rect(3100.0, 30.0, 20.0, 0.3)) + c[:1], type="area", subtype="Walls")
        for k in range(3):
            w = d.way(d.rect(1200.0 + 2.6 * k, 0.0, 2.6, 5.0), type="area", subtype="parking")
            d.relation([("way", w, "outer")], type="multipolygon", subtype="parking")
    _add(path, town)
    corners = OsmDoc("x", theta_deg=THETA).R @ np.array([[-5.0, -5.0, 60.0, 60.0], [-5.0, 25.0, -5.0, 25.0]])
    ll = enu_to_geodetic(corners.T, (11.57, 48.14))
    return path, truth, (*ll.min(0), *ll.max(0))


def test_a_town_map_is_refused_with_the_crop_as_hint(tmp_path):
    path, _, _ = _town(tmp_path)
    with pytest.raises(MapError, match="--around-parking"):
        _quiet(path)


def test_a_town_map_cropped_to_its_parking_area(tmp_path):
    path, truth, _ = _town(tmp_path)
    with pytest.warns(UserWarning, match="1 other area"):
        plan = read_floorplan(path, MapParams(around_parking_m=10.0))
    assert len(plan.spaces) == truth.spaces
    assert _extent(plan) < 80.0
    assert plan.lanes and max(lane.length for lane in plan.lanes) < 90.0  # the street, clipped


def test_a_town_map_cropped_to_a_lon_lat_box(tmp_path, capsys):
    path, truth, box = _town(tmp_path)
    plan = _quiet(path, MapParams(bbox=box))
    assert len(plan.spaces) == truth.spaces and _extent(plan) < 80.0
    args = ["geometry", str(path), "--out", str(tmp_path / "s.zarr"), "--json"]
    assert main(args + ["--bbox", ",".join(f"{v:.9f}" for v in box)]) == 0
    assert json.loads(capsys.readouterr().out)["parking_spaces"] == truth.spaces
    assert main(args + ["--around-parking"]) == 0
    assert json.loads(capsys.readouterr().out)["parking_spaces"] == truth.spaces


@pytest.mark.parametrize("box, said", [("1,2,3", "four numbers"), ("3,0,1,1", "x0 < x1"),
                                       ("100,0,200,1", "lon/lat"), ("11.0,40.0,11.001,40.001", "holds no")])
def test_a_bad_crop_is_refused(tmp_path, capsys, box, said):
    path, _, _ = _town(tmp_path)
    with pytest.raises(SystemExit) if said == "four numbers" else warnings.catch_warnings():
        code = main(["geometry", str(path), "--out", str(tmp_path / "s.zarr"), "--bbox", box])
        assert code == 2
    assert said in capsys.readouterr().err


def _spaces_in_and_outside_relations(doc: OsmDoc, relation_tags: dict, way_tags: dict) -> list[str]:
    """One space as a multipolygon relation of an untagged closed way, one as a tagged closed way in none: ids."""
    a = doc.rect(40.0, 40.0, 2.5, 5.0)
    rel = doc.relation([("way", doc.way(a + a[:1]), "outer")], type="multipolygon", **relation_tags)
    b = doc.rect(43.0, 40.0, 2.5, 5.0)
    return [f"r{rel}", f"w{doc.way(b + b[:1], **way_tags)}"]


@pytest.mark.parametrize("scheme", ["osm", "autoware"])
def test_every_scheme_reads_spaces_in_and_outside_relations(tmp_path, scheme):
    from tests.osm.maps import osm_lot_without_floor, vmb_lot

    if scheme == "osm":
        path, truth = osm_lot_without_floor(tmp_path / "lot.osm", theta_deg=0.0)
        tags = ({"amenity": "parking_space"}, {"amenity": "parking_space"})
    else:
        path, truth = vmb_lot(tmp_path / "lanelet2_map.osm", theta_deg=0.0, latlon=True)
        tags = ({"subtype": "parking"}, {"amenity": "parking_space"})
    tree = ET.parse(path)
    local = scheme == "autoware"
    doc = OsmDoc("x", local=local, local_offset=(81_234.5, 49_876.25))
    doc.next_id = 900_000
    ids = _spaces_in_and_outside_relations(doc, *tags)
    tree.getroot().extend(doc.nodes + doc.ways + doc.relations)
    tree.write(path)
    plan = _quiet(path)
    assert plan.profile == scheme
    assert len(plan.spaces) == truth.spaces + 2 and set(ids) <= {s.id for s in plan.spaces}

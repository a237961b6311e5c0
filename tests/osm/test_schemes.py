"""Other people's maps: Lanelet2 area relations, Autoware's Vector Map Builder scheme, a floor the map does not
draw; every space of the map in the plan, the GeoJSON and the store, or named with a reason."""

import json
import math
import warnings
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import shapely

from parkingtwin.cli import main
from parkingtwin.errors import MapError
from parkingtwin.osm import read_floorplan
from parkingtwin.osm.align import dominant_angle, edge_segments
from parkingtwin.osm.units import median_short_side
from parkingtwin.params import MapParams
from parkingtwin.tiles.store import TileStore
from tests.osm.maps import OsmDoc, lanelet2_lot, osm_lot_without_floor, vmb_lot


def _quiet(path, params=None):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return read_floorplan(path, params)


def _residual_deg(geoms) -> float:
    r = dominant_angle(edge_segments(list(geoms)))
    return min(r, 90.0 - r)


def _check_against_truth(plan, truth):
    assert len(plan.spaces) == truth.spaces
    assert len({s.id for s in plan.spaces}) == truth.spaces
    assert all(s.polygon.geom_type == "Polygon" and s.polygon.is_valid for s in plan.spaces)
    assert median_short_side([s.polygon for s in plan.spaces]) == pytest.approx(truth.slot_width_m, rel=0.02)
    assert _residual_deg(list(plan.solid.geoms) + [s.polygon for s in plan.spaces] + list(plan.floor.geoms)) < 0.5
    assert ((plan.theta_deg - truth.theta_deg + 45) % 90 - 45) == pytest.approx(0, abs=0.5)


def test_lanelet2_area_relations_of_open_ways(tmp_path):
    path, truth = lanelet2_lot(tmp_path / "lot.osm")
    plan = _quiet(path)
    assert plan.profile == "lanelet2" and plan.units == "geodetic"
    _check_against_truth(plan, truth)
    kinds = {s.id[0] for s in plan.spaces}
    assert kinds == {"r", "w"}  # relations of open or untagged ways; plain and repeated closed ways
    assert not plan.report["dropped"]


def test_lanelet_nodes_are_brought_to_metres(tmp_path):
    # the bounds' nodes belong to no classified way: they must still be projected, not left at the map centre
    path, truth = lanelet2_lot(tmp_path / "lot.osm")
    plan = _quiet(path)
    assert len(plan.lanes) == truth.lanes
    for lane in plan.lanes:
        assert lane.length == pytest.approx(truth.lane_length_m, rel=0.01)
        c = shapely.get_coordinates(lane)
        assert len(np.unique(np.round(c, 3), axis=0)) == len(c)


def test_lanelet2_lot_in_store_and_geojson(tmp_path, capsys):
    path, truth = lanelet2_lot(tmp_path / "lot.osm", rows=2, per_row=10)
    out = tmp_path / "twin.zarr"
    assert main(["geometry", str(path), "--out", str(out), "--geojson", str(tmp_path / "p.geojson"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["parking_spaces"] == truth.spaces and summary["dropped"] == {}
    features = json.loads((tmp_path / "p.geojson").read_text())["features"]
    assert sum(f["properties"]["kind"] == "parking_space" for f in features) == truth.spaces
    assert len(TileStore.open(out).spaces()) == truth.spaces


@pytest.mark.parametrize("latlon", [False, True])
def test_autoware_vector_map_builder_lot(tmp_path, latlon):
    path, truth = vmb_lot(tmp_path / "lanelet2_map.osm", latlon=latlon)
    plan = _quiet(path)
    assert plan.profile == "autoware" and "VMB" in plan.profile_reason
    assert plan.units == "local" and plan.origin_lonlat is None  # local_x/local_y, not a projection of lat/lon
    _check_against_truth(plan, truth)
    # a width-tagged linestring is the space's axis: spaces are width x the linestring's length
    rect = shapely.minimum_rotated_rectangle(plan.spaces[0].polygon)
    sides = sorted(np.linalg.norm(np.diff(shapely.get_coordinates(rect)[:3], axis=0), axis=1))
    assert sides == pytest.approx([2.5, 5.2], abs=1e-3)  # local_x/local_y are written to 0.1 mm
    assert plan.floor.area == pytest.approx(truth.floor_area_m2, rel=0.02)
    assert len(plan.lanes) == truth.lanes and all(lane.length == pytest.approx(truth.lane_length_m, rel=0.01)
                                                  for lane in plan.lanes)


def test_autoware_scheme_is_detected_without_the_generator(tmp_path):
    path, truth = vmb_lot(tmp_path / "lanelet2_map.osm")
    tree = ET.parse(path)
    tree.getroot().set("generator", "some_converter")
    tree.write(path)
    plan = _quiet(path)
    assert plan.profile == "autoware" and "gives roles to" in plan.profile_reason
    assert len(plan.spaces) == truth.spaces


def test_world_from_map_takes_local_coordinates(tmp_path):
    path, _ = vmb_lot(tmp_path / "lanelet2_map.osm")
    plan = _quiet(path)
    root = ET.parse(path).getroot()
    node = {n.get("id"): n for n in root.iter("node")}
    way = next(w for w in root.iter("way") if any(t.get("v") == "parking_lot" for t in w.iter("tag")))
    local = np.array(
        [
            [float(t.get("v")) for t in node[nd.get("ref")].iter("tag") if t.get("k") in ("local_x", "local_y")]
            for nd in way.iter("nd")
        ]
    )
    world = plan.to_world(local)
    assert shapely.Polygon(world).area == pytest.approx(plan.floor.area, rel=1e-6)
    assert np.allclose(plan.to_map(world), local, atol=1e-6)


def test_fallback_floor_is_square_to_the_plan(tmp_path):
    path, truth = osm_lot_without_floor(tmp_path / "lot.osm", theta_deg=31.0)
    with pytest.warns(UserWarning, match="no boundary or floor areas"):
        plan = read_floorplan(path)
    _check_against_truth(plan, truth)
    assert plan.floor.area == pytest.approx(plan.floor.envelope.area, rel=1e-9)  # an axis-aligned box
    structure = shapely.unary_union(list(plan.solid.geoms) + [s.polygon for s in plan.spaces])
    assert plan.floor.area == pytest.approx(structure.envelope.area, rel=0.02)


def _broken_lot(tmp_path):
    """A Lanelet2 lot plus spaces that cannot be used, each for another reason."""
    path, truth = lanelet2_lot(tmp_path / "lot.osm", rows=2, per_row=5)
    tree = ET.parse(path)
    root = tree.getroot()
    doc = OsmDoc("lanelet2")
    doc.next_id = 900_000
    a = doc.rect(200, 0, 2.5, 5)
    b = doc.rect(210, 0, 2.5, 5)
    two = doc.relation([("way", doc.way(a + a[:1]), "outer"), ("way", doc.way(b + b[:1]), "outer")],
                       type="multipolygon", subtype="parking")
    empty = doc.relation([], type="multipolygon", subtype="parking")
    line = doc.way([doc.node(0, -20), doc.node(0, -25)], type="area", subtype="parking", area="no")
    missing = doc.way([doc.node(5, -20), 77777777, 77777778], subtype="parking")
    root.extend(doc.nodes + doc.ways + doc.relations)
    tree.write(path)
    return path, truth, {"r" + str(two): "2 disjoint parts", "r" + str(empty): "has no member ways",
                         "w" + str(missing): "2 of its 3 nodes are missing"}, "w" + str(line)


def test_unusable_spaces_are_named_with_their_reason(tmp_path, capsys):
    path, truth, why, line = _broken_lot(tmp_path)
    with pytest.warns(UserWarning) as record:
        plan = read_floorplan(path)
    text = " ".join(str(w.message) for w in record)
    assert len(record) == 1 and "not used: 4 parking space" in text
    assert len(plan.spaces) == truth.spaces
    dropped = plan.report["dropped"]["parking_space"]
    for eid, reason in why.items():
        assert eid in dropped and reason in plan.report["dropped_why"][eid]
    assert main(["geometry", str(path), "--out", str(tmp_path / "s.zarr"), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert set(why) <= set(summary["dropped"]["parking_space"]) and summary["parking_spaces"] == len(plan.spaces)
    assert line in summary["dropped"]["parking_space"]


def test_a_level_without_spaces_says_so(tmp_path):
    doc = OsmDoc("JOSM")
    c = doc.rect(0, 0, 30, 20)
    doc.way(c + c[:1], amenity="parking")
    doc.way([doc.node(10, 5), doc.node(20, 5)], indoor="wall")
    with pytest.warns(UserWarning, match="the map has no parking spaces"):
        plan = read_floorplan(doc.write(tmp_path / "map.osm"))
    assert plan.spaces == [] and plan.floor.area == pytest.approx(600, rel=0.01)


def test_a_stray_node_far_away_is_refused(tmp_path):
    path, _ = osm_lot_without_floor(tmp_path / "lot.osm")
    tree = ET.parse(path)
    node = next(iter(tree.getroot().iter("node")))
    node.set("lat", str(float(node.get("lat")) + 1.0))  # 111 km north
    tree.write(path)
    with pytest.raises(MapError, match="the floor spans .* km"):
        _quiet(path)


def test_a_users_own_profile_file(tmp_path, capsys):
    doc = OsmDoc("in-house")
    for k in range(6):
        c = doc.rect(k * 2.4, 0, 2.4, 5.0)
        doc.way(c + c[:1], feature="stall", ref=f"S{k}")
    c = doc.rect(-1, -1, 17, 8)
    doc.way(c + c[:1], feature="deck")
    path = doc.write(tmp_path / "map.osm")
    profile = tmp_path / "inhouse.toml"
    profile.write_text(
        'name = "inhouse"\nunits = "geodetic"\n[[rules]]\nrole = "parking_space"\ntags = { feature = "stall" }\n'
        '[[rules]]\nrole = "boundary"\ntags = { feature = "deck" }\n'
    )
    plan = _quiet(path, MapParams(profile=str(profile)))
    assert plan.profile == "inhouse" and [s.name for s in plan.spaces] == [f"S{k}" for k in range(6)]
    assert plan.floor.area == pytest.approx(17 * 8, rel=0.01)
    profile.write_text('name = "inhouse"\nunits = "feet"\n')
    assert main(["geometry", str(path), "--out", str(tmp_path / "s.zarr"), "--profile", str(profile)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(profile) in err[0] and "'units' must be one of geodetic, map" in err[0]


def test_shipped_icpark_and_london_unchanged(icpark_plan):
    # the figures issue 15 must keep: 1,397 spaces, 2.50 m slots, 253 x 265 m
    s = icpark_plan.summary()
    assert s["parking_spaces"] == 1397 and s["slot_width_median_m"] == pytest.approx(2.5, abs=1e-4)
    assert s["extent_m"] == pytest.approx([253.27, 265.14], abs=0.01) and not s["dropped"].get("parking_space")
    assert math.isclose(s["theta_deg"], 39.0394, abs_tol=1e-3)


def test_osm_multipolygon_of_open_ways_keeps_its_hole(tmp_path):
    # the lot's outline drawn as two open ways, the ramp core as an inner ring: OSM's multipolygon rules
    doc = OsmDoc("JOSM")
    c = doc.rect(0, 0, 40, 30)
    a, b = doc.way(c[:3]), doc.way(c[2:] + c[:1])
    h = doc.rect(15, 10, 10, 8)
    inner = doc.way(h + h[:1])
    doc.relation([("way", a, "outer"), ("way", b, "outer"), ("way", inner, "inner")], type="multipolygon",
                 amenity="parking")
    for k in range(4):
        s = doc.rect(2 + 2.5 * k, 1, 2.5, 5)
        doc.way(s + s[:1], amenity="parking_space")
    plan = _quiet(doc.write(tmp_path / "map.osm"))
    assert plan.floor.area == pytest.approx(40 * 30 - 10 * 8, rel=0.01)
    assert len(plan.floor.geoms) == 1 and len(plan.floor.geoms[0].interiors) == 1
    assert len(plan.spaces) == 4 and not plan.report["dropped"] and not plan.report["repaired"]


def test_a_lanelet_tagged_as_parking_is_the_area_between_its_bounds(tmp_path):
    doc = OsmDoc("lanelet2")
    for k in range(3):
        left = doc.way([doc.node(2.5 * k, 0), doc.node(2.5 * k, 5)], type="line_thin")
        right = doc.way([doc.node(2.5 * (k + 1), 0), doc.node(2.5 * (k + 1), 5)], type="line_thin")
        doc.relation([("way", left, "left"), ("way", right, "right")], type="lanelet", subtype="parking")
    deleted = doc.way((c := doc.rect(50, 50, 2.5, 5)) + c[:1], type="area", subtype="parking")
    doc.ways[-1].set("action", "delete")  # JOSM keeps deleted elements in the file until upload
    plan = _quiet(doc.write(tmp_path / "map.osm"))
    assert len(plan.spaces) == 3 and f"w{deleted}" not in {s.id for s in plan.spaces}
    assert all(s.polygon.area == pytest.approx(12.5, rel=1e-3) for s in plan.spaces)

"""Bad maps: one clear error naming the file and the fault, exit code 2 and no traceback; repairable faults repaired."""

import subprocess
import sys

import pytest

from parkingtwin.cli import main
from parkingtwin.errors import MapError
from parkingtwin.osm import read_floorplan
from tests.conftest import write_osm

SQUARE = {1: (0.0, 0.0), 2: (0.0003, 0.0), 3: (0.0003, 0.0002), 4: (0.0, 0.0002)}
SPACE = {10: (0.0001, 0.00005), 11: (0.000122, 0.00005), 12: (0.000122, 0.0001), 13: (0.0001, 0.0001)}


def _lot(tmp_path, ways_extra=(), nodes_extra=None, boundary=(1, 2, 3, 4, 1)):
    nodes = {**SQUARE, **SPACE, **(nodes_extra or {})}
    ways = [(1, list(boundary), {"amenity": "parking"}),
            (2, [10, 11, 12, 13, 10], {"amenity": "parking_space"}), *ways_extra]
    return write_osm(tmp_path / "map.osm", nodes, ways)


def _cli(path, tmp_path, *extra):
    return subprocess.run(
        [sys.executable, "-m", "parkingtwin.cli", "geometry", str(path), "--out", str(tmp_path / "s.zarr"), *extra],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def test_not_xml(tmp_path):
    path = tmp_path / "map.osm"
    path.write_text("this is not a map {")
    r = _cli(path, tmp_path)
    assert r.returncode == 2
    assert str(path) in r.stderr and "not OSM XML" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_other_xml(tmp_path):
    path = tmp_path / "map.osm"
    path.write_text("<gpx><trk/></gpx>")
    with pytest.raises(MapError, match="root element <gpx>"):
        read_floorplan(path)


def test_empty_map(tmp_path):
    path = tmp_path / "map.osm"
    path.write_text("<?xml version='1.0'?><osm version='0.6'></osm>")
    assert main(["geometry", str(path), "--out", str(tmp_path / "s.zarr")]) == 2
    with pytest.raises(MapError, match="has no ways"):
        read_floorplan(path)


def test_missing_file(tmp_path, capsys):
    assert main(["geometry", str(tmp_path / "nope.osm"), "--out", str(tmp_path / "s.zarr")]) == 2
    assert "nope.osm: file not found" in capsys.readouterr().err


def test_all_nodes_at_one_point(tmp_path):
    nodes = {k: (0.001, 0.001) for k in (1, 2, 3, 4)}
    path = write_osm(tmp_path / "map.osm", nodes, [(1, [1, 2, 3, 4, 1], {"amenity": "parking"})])
    r = _cli(path, tmp_path)
    assert r.returncode == 2 and "all nodes of the map are at one point" in r.stderr and "Traceback" not in r.stderr


def test_unknown_profile(tmp_path):
    r = _cli(_lot(tmp_path), tmp_path, "--profile", "citygml")
    assert (
        r.returncode == 2
        and "unknown tag profile 'citygml'" in r.stderr
        and "known: auto, autoware, icpark, lanelet2, osm" in r.stderr
    )


def test_unrecognised_tags(tmp_path):
    path = write_osm(tmp_path / "map.osm", SQUARE, [(1, [1, 2, 3, 4, 1], {"landuse": "forest"})])
    with pytest.raises(MapError, match="no known tag profile matches"):
        read_floorplan(path)


def test_dangling_refs_are_dropped_with_a_warning(tmp_path):
    path = _lot(tmp_path, ways_extra=[(3, [1, 999, 3], {"indoor": "wall"}), (4, [998, 997], {"indoor": "wall"})])
    with pytest.warns(
        UserWarning, match=r"not used: 1 wall \(w4 2 of its 2 nodes are missing.*repaired: 1 wall \(w3 1 of its 3"
    ):
        plan = read_floorplan(path)
    assert len(plan.spaces) == 1 and plan.solid.area > 0
    assert plan.report["dropped"] == {"wall": ["w4"]} and plan.report["repaired"] == {"wall": ["w3"]}


def test_unclosed_outer_wall_is_closed_with_a_warning(tmp_path):
    with pytest.warns(UserWarning, match=r"repaired: 1 boundary \(w1 open ring closed \(gap 22.1 m\)"):
        plan = read_floorplan(_lot(tmp_path, boundary=(1, 2, 3, 4)))
    assert plan.floor.area == pytest.approx(read_floorplan(_lot(tmp_path)).floor.area, rel=1e-9)


def test_self_intersecting_polygon_is_repaired_with_a_warning(tmp_path):
    bow = {20: (0.00015, 0.00012), 21: (0.00020, 0.00017), 22: (0.00020, 0.00012), 23: (0.00015, 0.00017)}
    path = _lot(tmp_path, ways_extra=[(5, [20, 21, 22, 23, 20], {"indoor": "column"})], nodes_extra=bow)
    with pytest.warns(UserWarning, match="repaired: 1 column \\(w5 self-intersecting; made valid"):
        plan = read_floorplan(path)
    assert plan.solid.is_valid and plan.solid.area > 0
    r = _cli(path, tmp_path, "--json")
    assert r.returncode == 0 and "warning:" in r.stderr and "Traceback" not in r.stderr


def test_geodetic_map_out_of_range(tmp_path):
    nodes = {1: (0, 0), 2: (300, 0), 3: (300, 200), 4: (0, 200)}
    path = write_osm(tmp_path / "map.osm", nodes, [(1, [1, 2, 3, 4, 1], {"amenity": "parking"})])
    with pytest.raises(MapError, match="outside lat/lon range"):
        read_floorplan(path)


def test_a_level_asked_of_a_map_without_levels_is_refused(tmp_path, capsys):
    """`geometry MAP --level 3` on a map of one floor exited 0 and its store said level 3."""
    from tests.osm.maps import vmb_lot

    path, _ = vmb_lot(tmp_path / "lot.osm")
    assert main(["geometry", str(path), "--level", "3", "--out", str(tmp_path / "s.zarr")]) == 2
    err = capsys.readouterr().err
    assert "no levels" in err and "--level" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s.zarr").exists()

import math
import warnings

import numpy as np
import pytest
import shapely

from parkingtwin.errors import MapError
from parkingtwin.osm import read_floorplan, read_osm_xml
from parkingtwin.osm.align import dominant_angle, edge_segments
from parkingtwin.osm.units import enu_to_geodetic, geodetic_to_enu, median_short_side
from parkingtwin.params import MapParams
from tests.conftest import ICPARK, LONDON, write_osm


def test_icpark_profile_spaces_scale_and_area(icpark_plan):
    p = icpark_plan
    assert p.profile == "icpark" and p.units == "map"
    assert len(p.spaces) == 1397
    assert median_short_side([s.polygon for s in p.spaces]) == pytest.approx(2.5, rel=0.02)
    # the paper's 68,000 m2 (about 255 m x 267 m) is the lot's aligned extent; the outer wall encloses less
    w, h = p.bounds[2] - p.bounds[0], p.bounds[3] - p.bounds[1]
    assert w * h == pytest.approx(68_000, rel=0.05)
    assert 50_000 < p.floor.area < w * h
    assert all(s.polygon.within(p.floor.buffer(1.0)) for s in p.spaces)


def test_icpark_is_axis_aligned_after_rotation(icpark_plan):
    p = icpark_plan
    segs = edge_segments(list(p.solid.geoms) + [s.polygon for s in p.spaces])
    residual = dominant_angle(segs)
    assert min(residual, 90 - residual) < 0.5
    d = segs[:, 1] - segs[:, 0]
    length = np.hypot(d[:, 0], d[:, 1])
    off_axis = np.degrees(np.arctan2(np.abs(d[:, 1]), np.abs(d[:, 0])))
    off_axis = np.minimum(off_axis, 90 - off_axis)
    # most of the wall and slot length runs along x or y (the lot has a few diagonal rows)
    assert length[off_axis < 0.5].sum() / length.sum() > 0.8


def test_icpark_world_from_map_brings_map_coordinates_in(icpark_plan):
    raw = read_osm_xml(ICPARK)
    way = next(w for w in raw.ways if w.tags.get("sType") == "1002" and w.tags.get("name") == "1296")
    space = next(s for s in icpark_plan.spaces if s.id == f"w{way.id}")
    world = icpark_plan.to_world(raw.lonlat[way.nodes])
    assert np.allclose(world, np.asarray(space.polygon.exterior.coords), atol=1e-6)
    assert np.allclose(icpark_plan.to_map(world), raw.lonlat[way.nodes], atol=1e-12)
    assert space.name == "1296"


def test_space_ids_are_stable(icpark_plan):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        again = read_floorplan(ICPARK)
    assert [s.id for s in again.spaces] == [s.id for s in icpark_plan.spaces]
    assert len({s.id for s in again.spaces}) == 1397


def test_london_level0_walls_columns_spaces_in_metres():
    with pytest.warns(UserWarning, match="using level 0"):
        p = read_floorplan(LONDON)
    assert p.profile == "lanelet2" and p.level == "0" and p.units == "geodetic"
    assert len(p.spaces) == 12 and len(p.solid.geoms) > 10 and len(p.lanes) > 0
    w, h = p.bounds[2] - p.bounds[0], p.bounds[3] - p.bounds[1]
    assert 45 < w < 60 and 30 < h < 42  # about 54 m x 36 m
    rects = [shapely.minimum_rotated_rectangle(s.polygon) for s in p.spaces]
    sides = np.array([sorted(np.linalg.norm(np.diff(shapely.get_coordinates(r)[:3], axis=0), axis=1)) for r in rects])
    # level 0 holds wide disabled bays, 2.8 m x 5.1 m in the map
    assert np.all((sides[:, 0] > 2.2) & (sides[:, 0] < 3.2) & (sides[:, 1] > 4.4) & (sides[:, 1] < 5.6))


def test_london_level1_standard_bays():
    p = read_floorplan(LONDON, MapParams(level="1"))
    assert p.level == "1" and len(p.spaces) == 34
    assert median_short_side([s.polygon for s in p.spaces]) == pytest.approx(2.4, abs=0.15)


def test_unknown_level_lists_the_levels():
    with pytest.raises(MapError, match="its levels: 0, 1, 2"):
        read_floorplan(LONDON, MapParams(level="99"))


def test_enu_matches_haversine_and_inverts():
    origin = (-0.0868, 51.5021)
    pts = np.array([[-0.0868, 51.5021], [-0.0861, 51.5021], [-0.0868, 51.5026]])
    en = geodetic_to_enu(pts, origin)
    r = 6_371_000.0
    east = r * math.radians(0.0007) * math.cos(math.radians(51.5021))
    north = r * math.radians(0.0005)
    assert en[1, 0] == pytest.approx(east, rel=4e-3) and abs(en[1, 1]) < 0.05
    assert en[2, 1] == pytest.approx(north, rel=4e-3) and abs(en[2, 0]) < 1e-6
    assert np.allclose(enu_to_geodetic(en, origin), pts, atol=1e-10)


def _standard_osm(tmp_path, lat0=48.1, lon0=11.5):
    # a 30 m x 20 m lot with one wall and three 2.5 m x 5 m spaces, in real degrees
    m_lat = 1 / 111_132.0
    m_lon = 1 / (111_320.0 * math.cos(math.radians(lat0)))

    def pt(x: float, y: float) -> tuple[float, float]:
        return lon0 + x * m_lon, lat0 + y * m_lat

    nodes = {1: pt(0, 0), 2: pt(30, 0), 3: pt(30, 20), 4: pt(0, 20), 5: pt(10, 10), 6: pt(20, 10)}
    ways = [(100, [1, 2, 3, 4, 1], {"amenity": "parking", "parking": "underground"}),
            (101, [5, 6], {"indoor": "wall"})]
    nid = 10
    for k in range(3):
        x = 2 + 2.5 * k
        for dx, dy in ((0, 1), (2.5, 1), (2.5, 6), (0, 6)):
            nodes[nid] = pt(x + dx, dy)
            nid += 1
        ways.append(
            (200 + k, [nid - 4, nid - 3, nid - 2, nid - 1, nid - 4], {"amenity": "parking_space", "ref": f"A{k}"})
        )
    return write_osm(tmp_path / "lot.osm", nodes, ways)


def test_standard_osm_profile(tmp_path):
    p = read_floorplan(_standard_osm(tmp_path))
    assert p.profile == "osm" and p.units == "geodetic"
    assert [s.name for s in p.spaces] == ["A0", "A1", "A2"]
    assert median_short_side([s.polygon for s in p.spaces]) == pytest.approx(2.5, abs=0.01)
    assert p.floor.area == pytest.approx(600, rel=0.01)
    # the line wall is buffered to the default 0.20 m
    assert p.solid.area == pytest.approx(10 * 0.2, rel=0.02)


def test_profile_override(tmp_path):
    path = _standard_osm(tmp_path)
    with pytest.raises(MapError, match="finds no usable walls"):
        read_floorplan(path, MapParams(profile="icpark"))
    with pytest.raises(MapError, match="unknown tag profile"):
        read_floorplan(path, MapParams(profile="citygml"))

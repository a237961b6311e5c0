"""Coplanar merging for the coarse levels: a wall run becomes one quad, the area and facing of what stays are kept,
what is narrower than the level's error goes, a floor's narrow gaps close without leaving its squares."""

import numpy as np
import pytest
import shapely
import trimesh

from parkingtwin.geometry.mesh import triangulate
from parkingtwin.geometry.planar import merge_coplanar, merge_flat


def _wall_run(n: int, length_m: float, height_m: float) -> tuple[np.ndarray, np.ndarray]:
    """A straight wall along +x facing -y, in ``n`` segments of two triangles each."""
    xs = np.linspace(0.0, length_m, n + 1)
    v = np.array([(x, 0.0, z) for x in xs for z in (0.0, height_m)])
    f = []
    for k in range(n):
        a, b, c, d = 2 * k, 2 * k + 2, 2 * k + 3, 2 * k + 1  # bottom-left, bottom-right, top-right, top-left
        f += [[a, b, c], [a, c, d]]
    return v, np.array(f)


def _normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    return trimesh.Trimesh(v, f, process=False).face_normals


def test_a_straight_wall_run_becomes_one_quad_facing_as_it_did():
    v, f = _wall_run(12, 6.0, 3.0)
    mv, mf, labels = merge_coplanar(v, f, np.zeros(len(f), int))
    assert len(mf) == 2 and (labels == 0).all()
    assert trimesh.Trimesh(mv, mf, process=False).area == pytest.approx(18.0)
    assert np.allclose(_normals(mv, mf), _normals(v, f)[0])


def test_different_labels_and_planes_never_merge():
    v, f = _wall_run(4, 4.0, 3.0)
    v2 = v + [0, 1.0, 0]  # a parallel wall a metre away
    both_v, both_f = np.concatenate([v, v2]), np.concatenate([f, f + len(v)])
    labels = np.r_[np.zeros(len(f), int), np.zeros(4, int), np.ones(4, int)]  # the second wall in two colours
    _, mf, out = merge_coplanar(both_v, both_f, labels)
    assert len(mf) == 6 and sorted(np.bincount(out)) == [2, 4]


def test_parts_narrower_than_the_error_are_dropped_wide_ones_kept():
    # a roof: a 0.2 m wall top running into a 6 m x 6 m block top, one polygon
    top = shapely.union_all([shapely.box(0, 0, 6, 6), shapely.box(6, 2.9, 30, 3.1)])
    tv, tf = triangulate(top, 3.0, True)
    wall_v, wall_f = _wall_run(1, 0.3, 3.0)  # a 0.3 m wall stub
    v, f = np.concatenate([tv, wall_v + [40, 0, 0]]), np.concatenate([tf, wall_f + len(tv)])
    mv, mf, _ = merge_coplanar(v, f, np.zeros(len(f), int), min_width_m=0.5)
    m = trimesh.Trimesh(mv, mf, process=False)
    assert m.area == pytest.approx(36.0, abs=1e-6)  # the block stays whole; the top's strip and the stub go
    assert (m.face_normals[:, 2] > 0.999).all()
    keep_all = merge_coplanar(v, f, np.zeros(len(f), int), min_width_m=0.1)
    assert trimesh.Trimesh(*keep_all[:2], process=False).area == pytest.approx(36 + 24 * 0.2 + 0.9, abs=1e-6)


def test_a_floor_closes_its_narrow_gaps_keeps_its_rooms_and_stays_in_its_squares():
    squares = shapely.union_all([shapely.box(0, 0, 16, 16), shapely.box(16, 0, 32, 16)])
    floor = squares.difference(shapely.union_all([shapely.box(10, 0, 10.2, 12),  # a wall 0.2 m thick
                                                  shapely.box(20, 4, 26, 10)]))  # a room 6 m across
    v, f = triangulate(floor, 0.0, True)
    mv, mf = merge_flat(v, f, 0.5, squares)
    m = trimesh.Trimesh(mv, mf, process=False)
    assert m.area == pytest.approx(32 * 16 - 36, abs=1e-6) and (m.face_normals[:, 2] > 0.999).all()
    assert mv[:, 0].min() >= 0 and mv[:, 0].max() <= 32 and mv[:, 1].min() >= 0 and mv[:, 1].max() <= 16
    assert len(mf) < len(f)
    down_v, down_f = merge_flat(v, f[:, ::-1], 0.0, squares)  # a ceiling faces down, and still does
    assert (trimesh.Trimesh(down_v, down_f, process=False).face_normals[:, 2] < -0.999).all()


def test_closing_keeps_every_bit_of_the_floor_and_lays_it_under_dropped_tops():
    """A floor drawn at 39 deg with acute corners (ICPARK's) loses nothing to the closing (mitred buffers alone took
    0.8 m2 off a pillar's corner there), and the footprint of a top the level drops gets floor under it."""
    squares = shapely.box(0, 0, 32, 32)
    site = shapely.affinity.rotate(shapely.box(4, 4, 28, 20), 39, origin=(16, 12))
    pillar = shapely.affinity.rotate(shapely.box(14, 10, 15.2, 11.8), 39, origin=(16, 12))
    wedge = shapely.Polygon([(6, 24), (26, 25), (6, 25.3)])  # an acute sliver of floor
    floor = shapely.union_all([site.difference(pillar), wedge]).intersection(squares)
    v, f = triangulate(floor, 0.0, True)
    mv, mf = merge_flat(v, f, 0.64, squares)
    out = shapely.union_all([shapely.Polygon(t[:, :2]) for t in mv[mf]])
    assert floor.difference(out).area < 5e-3 and out.difference(floor.buffer(0.5)).area < 1e-6  # (grid snapping)
    assert not out.contains(pillar.centroid)  # a 1.2 m pillar is wider than the fill: its hole stays
    mv, mf = merge_flat(v, f, 0.64, squares, under=pillar)  # its top dropped: floor under it
    out = shapely.union_all([shapely.Polygon(t[:, :2]) for t in mv[mf]])
    assert out.contains(pillar.centroid) and floor.union(pillar).difference(out).area < 5e-3

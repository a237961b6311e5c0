import numpy as np
import pytest
import shapely

from parkingtwin.geometry.sdf import (
    Raster,
    raster_for,
    rasterize,
    signed_distance_2d,
    truncate,
    tsdf_3d,
    zero_level_polygons,
)


def test_rasterize_uses_pixel_centres_and_holes():
    r = Raster(0.0, 0.0, 0.1, 40, 30)
    square = shapely.box(0.5, 0.5, 3.5, 2.5).difference(shapely.box(1.5, 1.0, 2.0, 2.0))
    m = rasterize(square, r)
    assert m.sum() == 30 * 20 - 5 * 10
    # a polygon edge through pixel centres: the row of centres exactly on it is decided by the exact test
    thin = rasterize(shapely.box(0.5, 0.5, 1.5, 0.96), r)
    assert thin.sum() == 10 * 5


def test_signed_distance_sign_and_values():
    r = Raster(0.0, 0.0, 0.1, 100, 100)
    free = ~rasterize(shapely.box(4.0, 4.0, 6.0, 6.0), r)  # a 2 m column in a 10 m room (room edge solid by padding)
    free[0, :] = free[-1, :] = free[:, 0] = free[:, -1] = False
    phi = signed_distance_2d(free, 0.1)
    # pixel centres at x = 4.55 (in the column, 0.55 m from its edge x = 4) and x = 7.05 (free, 1.05 m from x = 6)
    assert phi[50, 45] == pytest.approx(-0.55, abs=1e-5)
    assert phi[50, 70] == pytest.approx(1.05, abs=1e-5)
    assert phi[50, 59] == pytest.approx(-0.05, abs=1e-6) and phi[50, 60] == pytest.approx(0.05, abs=1e-6)
    t = truncate(phi, 0.4)
    assert t.max() == pytest.approx(0.4) and t.min() == pytest.approx(-0.4)
    v = tsdf_3d(t, np.array([-0.1, 0.05, 1.5, 3.2]), 3.0, 0.4)
    assert v[0, 50, 70] == pytest.approx(-0.1, abs=1e-6)  # in the slab
    assert v[1, 50, 70] == pytest.approx(0.05, abs=1e-6)  # 5 cm above the floor
    assert v[2, 50, 70] == pytest.approx(0.4) and v[2, 50, 45] == pytest.approx(-0.4)
    assert v[3, 50, 70] == pytest.approx(-0.2, abs=1e-6)  # above the storey


def test_zero_level_set_recovers_the_plan():
    room = (
        shapely.box(0, 0, 20, 12).difference(shapely.box(5, 5, 5.6, 5.6)).difference(shapely.Point(14, 6).buffer(0.4))
    )
    r = raster_for(room.bounds, 0.1, 1.0)
    phi = signed_distance_2d(rasterize(room, r), 0.1)
    free = zero_level_polygons(phi, r, 0.05)
    # marching squares chamfers corners by half a voxel and simplification moves edges by at most its tolerance
    assert free.hausdorff_distance(room) <= 0.05 * np.sqrt(2) + 1e-9
    assert free.symmetric_difference(room).area / room.area < 0.01
    assert sum(len(p.interiors) for p in free.geoms) == 2

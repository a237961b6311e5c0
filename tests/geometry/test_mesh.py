import numpy as np
import pytest
import shapely

from parkingtwin.geometry import Surface, build_static_twin
from parkingtwin.geometry.samples import floor_positions, wall_positions
from parkingtwin.osm.floorplan import FloorPlan
from parkingtwin.params import GeometryParams
from parkingtwin.tiles import TileGrid
from parkingtwin.tiles.build import assemble, mesh_quality


def _plan(floor, solid) -> FloorPlan:
    return FloorPlan("test", "osm", None, (), "geodetic", None, None, 0.0, np.eye(4), shapely.MultiPolygon([floor]),
                     shapely.MultiPolygon(list(getattr(solid, "geoms", [solid]))), [], [], [], 0.3)


@pytest.fixture(scope="module")
def small_twin():
    # columns that straddle tile edges, one whose face lies exactly on the edge x = 16, and a diagonal wall
    floor = shapely.box(0.3, 0.3, 39.7, 23.7)
    solid = shapely.union_all([shapely.box(15.5, 5, 16.0, 6), shapely.box(7.8, 15.7, 8.4, 16.3),
                               shapely.box(31.7, 7.7, 32.3, 8.3),
                               shapely.LineString([(20, 12), (28, 20)]).buffer(0.1, cap_style="flat")])
    plan = _plan(floor, solid)
    grid = TileGrid.covering(plan.site.bounds, 16.0)
    return build_static_twin(plan, GeometryParams(), grid.all(), 16.0), plan


def _welded(twin):
    from parkingtwin.geometry import merge_meshes
    return merge_meshes(list(twin.meshes.values()))


def test_tiles_meet_without_cracks_and_close_the_solid(small_twin):
    twin, plan = small_twin
    q = mesh_quality(_welded(twin))
    assert q["open_edges"] == 0 and q["non_manifold_edges"] == 0
    assert q["degenerate_faces"] == 0 and q["duplicate_faces"] == 0
    assert q["watertight"] and q["winding_consistent"]
    p = twin.params
    solid_area = plan.site.area - twin.free.area
    assert q["volume_m3"] == pytest.approx(solid_area * p.storey_height_m + plan.site.area * p.slab_m, rel=1e-5)


def test_floor_walls_and_ceiling_enclose_the_free_volume(small_twin):
    """The level set proper: floor, walls and ceiling close the storey's air without a crack, facing into it."""
    from parkingtwin.geometry import TileMesh, merge_meshes

    twin, _ = small_twin
    m = merge_meshes(list(twin.meshes.values()))
    keep = np.isin(m.surface, [Surface.FLOOR, Surface.WALL, Surface.CEILING])
    ceiling = m.surface == Surface.CEILING
    assert ceiling.any() and np.allclose(m.face_normals[ceiling], [0, 0, -1])
    assert np.allclose(m.vertices[m.faces[ceiling]][..., 2], twin.params.storey_height_m)
    air = TileMesh(m.vertices, m.faces[keep], np.zeros(int(keep.sum()), np.uint8), m.walls)  # ceiling counted too
    q = mesh_quality(air)
    assert q["open_edges"] == 0 and q["non_manifold_edges"] == 0 and q["winding_consistent"]
    # normals face into the air: the enclosed volume comes out negative
    assert q["volume_m3"] == pytest.approx(-twin.free.area * twin.params.storey_height_m, rel=1e-5)
    assert mesh_quality(m)["ceiling_faces"] == int(ceiling.sum())


def test_no_ceiling_for_an_open_deck(small_twin):
    twin, plan = small_twin
    grid = TileGrid.covering(plan.site.bounds, 16.0)
    open_deck = build_static_twin(plan, GeometryParams(ceiling=False), [(1, 0)], 16.0)
    m = open_deck.meshes[(1, 0)]
    assert not (m.surface == Surface.CEILING).any() and open_deck.samples[(1, 0)].n_ceiling == 0
    assert len(m.faces) < len(twin.meshes[(1, 0)].faces) and grid.ni > 1


def test_normals_face_free_space(small_twin):
    twin, _ = small_twin
    for m in twin.meshes.values():
        n = m.face_normals
        c = m.vertices[m.faces].mean(1)
        floor = m.surface == Surface.FLOOR
        assert np.allclose(n[floor], [0, 0, 1])
        walls = m.surface == Surface.WALL
        probe = c[walls, :2] + 0.02 * n[walls, :2]
        assert shapely.contains_xy(twin.free, probe[:, 0], probe[:, 1]).all()
        assert np.allclose(n[m.surface == Surface.BOTTOM], [0, 0, -1])


def test_wall_on_a_tile_edge_is_built_once(small_twin):
    twin, _ = small_twin
    walls = np.concatenate([m.walls for m in twin.meshes.values()])
    on_edge = (
        (np.abs(walls[:, :, 0] - 16.0) < 1e-9).all(1)
        & (walls[:, :, 1] >= 5 - 1e-9).all(1)
        & (walls[:, :, 1] <= 6 + 1e-9).all(1)
    )
    assert on_edge.sum() == 1


def test_samples_cover_the_free_floor(small_twin):
    twin, _ = small_twin
    p = twin.params
    n_floor = sum(s.n_floor for s in twin.samples.values())
    assert n_floor * p.floor_texel_m ** 2 == pytest.approx(twin.free.area, rel=0.002)
    s = twin.samples[(1, 0)]
    xyz, idx = floor_positions(s)
    assert len(xyz) == s.n_floor and (xyz[:, 2] == 0).all()
    assert shapely.contains_xy(twin.free, xyz[:, 0].numpy(), xyz[:, 1].numpy()).mean() > 0.999
    assert s.n_ceiling * p.ceiling_texel_m ** 2 == pytest.approx(s.n_floor * p.floor_texel_m ** 2, rel=0.01)
    wxyz, wn = wall_positions(s)
    assert len(wxyz) == s.n_wall and ((wxyz[:, 2] > 0) & (wxyz[:, 2] < p.storey_height_m)).all()
    probe = (wxyz[:, :2] + 0.02 * wn[:, :2]).numpy()
    assert shapely.contains_xy(twin.free, probe[:, 0], probe[:, 1]).all()


def test_icpark_mesh_quality(icpark_store):
    store, summary, plan = icpark_store
    m = assemble(store)
    q = mesh_quality(m)
    assert q["open_edges"] == 0 and q["non_manifold_edges"] == 0 and q["watertight"]
    assert q["degenerate_faces"] == 0 and q["duplicate_faces"] == 0
    # light: the paper's OSM prior has 0.22 M vertices for a region
    assert summary["vertices"] < 100_000 and summary["vertices_per_m2"] < 2
    # samples resolve 12-15 cm lines: at least 5 floor texels across
    assert store.attrs["params"]["geometry"]["floor_texel_m"] <= 0.025
    assert summary["floor_samples"] * 0.02 ** 2 == pytest.approx(summary["mesh_free_area_m2"], rel=0.01)
    assert summary["free_area_m2"] == plan.summary()["free_area_m2"]  # what `store info` says

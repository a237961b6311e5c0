"""The 3D Tiles tileset: its quadtree of levels, the store's incremental rebuild, its place on the Earth, and every
GLB checked by the Khronos glTF-Validator."""

import io
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from parkingtwin.cli import main
from parkingtwin.osm import read_floorplan
from parkingtwin.osm.units import enu_to_geodetic, geodetic_to_enu
from parkingtwin.tiles.build import export_store
from parkingtwin.tiles.cache import TileCache
from parkingtwin.tiles.lod import (
    LodNode,
    merge_glbs,
    pack_shelves,
    quadtree,
    tree_depth,
)
from parkingtwin.tiles.store import TileStore
from parkingtwin.tiles.synthetic import synthetic_update
from parkingtwin.tiles.tileset import (
    GE_PER_TEXEL,
    Origin,
    root_transform,
    write_tileset,
)
from tests.tiles.validators import validate


def _nodes(t: dict) -> list[dict]:
    return [t] + [n for c in t.get("children", []) for n in _nodes(c)]


def test_quadtree_covers_each_tile_once_up_to_one_root():
    tiles = [(i, j) for i in range(5) for j in range(3) if (i + j) % 3]
    depth = tree_depth(5, 3)
    tree = quadtree(tiles, depth)
    assert depth == 3 and [n for n in tree if n.level == depth] == [LodNode(3, 0, 0)]
    for node, kids in tree.items():
        assert all(k.parent() == node for k in kids) and (node.level == 0) == (not kids)
        assert len(kids) <= 4
    leaves = {(n.i, n.j) for n in tree if n.level == 0}
    assert leaves == set(tiles)
    # a parent covers exactly the tiles of its subtree
    for node in tree:
        b = node.bounds(16.0)
        under = [t for t in tiles if b[0] <= t[0] * 16 < b[2] and b[1] <= t[1] * 16 < b[3]]
        assert len(under) == sum(1 for n in tree if n.level == 0 and _under(n, node))


def _under(leaf: LodNode, node: LodNode) -> bool:
    while leaf.level < node.level:
        leaf = leaf.parent()
    return leaf == node


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 300), st.integers(1, 300)), min_size=1, max_size=14))
def test_shelf_packing_never_overlaps(sizes):
    at, h, w = pack_shelves(sizes, pad=2)
    boxes = [(r - 2, c - 2, r + s[0] + 2, c + s[1] + 2) for (r, c), s in zip(at, sizes, strict=False)]
    for a in range(len(boxes)):
        assert boxes[a][0] >= 0 and boxes[a][1] >= 0 and boxes[a][2] <= h and boxes[a][3] <= w
        for b in range(a):
            p, q = boxes[a], boxes[b]
            assert p[2] <= q[0] or q[2] <= p[0] or p[3] <= q[1] or q[3] <= p[1]


def _textured_glb(colour: tuple[int, int, int], x0: float, size: int) -> bytes:
    from PIL import Image

    img = np.zeros((size, size, 3), np.uint8)
    img[: size // 2] = colour  # top half coloured, bottom half black
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(img))
    v = np.array([[x0, 0, 0], [x0 + 1, 0, 0], [x0 + 1, 0, -1], [x0, 0, -1]], float)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    m = trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], visual=trimesh.visual.TextureVisuals(uv=uv, material=material),
                        process=False)
    return trimesh.Scene([m]).export(file_type="glb")


def test_merged_content_keeps_geometry_and_each_texel_where_it_was(tmp_path):
    glbs = [_textured_glb((255, 0, 0), 0.0, 64), _textured_glb((0, 255, 0), 1.0, 128)]
    glb, factor = merge_glbs(glbs, max_px=2048)
    assert factor == 2.0
    scene = trimesh.load(io.BytesIO(glb), file_type="glb", force="scene", process=False)
    (m,) = scene.dump()
    assert len(m.faces) == 4 and len(m.vertices) == 8
    tex = np.asarray(m.visual.material.baseColorTexture.convert("RGB"))
    assert tex.shape[0] * tex.shape[1] < (64 * 64 + 128 * 128) / 2  # halved, packed
    uv = np.asarray(m.visual.uv)
    for k, colour in ((0, (255, 0, 0)), (4, (0, 255, 0))):  # the top half of each quad's texture is its colour
        lo, hi = uv[k], uv[k + 2]  # the quad's uv (0, 0) and (1, 1), remapped into the atlas
        for (u, v), want in (((0.5, 0.75), colour), ((0.5, 0.25), (0, 0, 0))):
            p = lo + (hi - lo) * (u, v)
            assert tuple(
                int(x) for x in tex[int((1 - p[1]) * tex.shape[0]), int(p[0] * tex.shape[1])]
            ) == pytest.approx(want, abs=12)
    small, factor = merge_glbs(glbs, max_px=64)
    img = trimesh.load(io.BytesIO(small), file_type="glb", force="scene").dump()[0].visual.material.baseColorTexture
    assert max(img.size) <= 64 and factor > 2.0
    (tmp_path / "m.glb").write_bytes(glb)
    assert validate([tmp_path / "m.glb"])[0]["errors"] == 0


def _commit(store: TileStore, xy: tuple[float, float], seq: int) -> set:
    update = synthetic_update(store, np.array(xy), np.random.default_rng(seq), radius_m=3.0, per_tile=3000)
    with TileCache(store) as cache:
        for tile, obs in update.items():
            cache.fuse(tile, "r1", seq, obs)
    return set(update)


def test_tileset_levels_rebuild_only_what_changed_and_every_glb_validates(fresh_store, tmp_path):
    store = TileStore.open(fresh_store().path, mode="r+")
    _commit(store, (20.0, 8.0), 1)
    r = write_tileset(store, tmp_path / "ts")
    ts = json.loads((tmp_path / "ts" / "tileset.json").read_text())
    nodes = _nodes(ts["root"])
    leaves = [n for n in nodes if not n.get("children")]
    assert len(leaves) == len(store.tiles) == r["tiles"] and r["levels"] > 1 and r["files_written"] == len(nodes)
    assert all(n["geometricError"] == 0 for n in leaves)
    for n in nodes:
        for c in n.get("children", []):
            assert n["refine"] == "REPLACE" and c["geometricError"] < n["geometricError"]
            assert c["extras"]["level"] == n["extras"]["level"] - 1
        path = tmp_path / "ts" / n["content"]["uri"]  # resolves as a file: the version is in the name
        assert path.exists() and n["content"]["uri"].endswith(f"_v{n['extras']['version']}.glb")
    assert ts["root"]["geometricError"] == pytest.approx(GE_PER_TEXEL * 0.02 * 2 ** (r["levels"] - 1), rel=0.3)
    assert ts["geometricError"] > ts["root"]["geometricError"]
    export_store(store, tmp_path / "floor.glb")  # and the whole-floor GLB beside them
    reports = validate(sorted((tmp_path / "ts").rglob("*.glb")) + [tmp_path / "floor.glb"])
    assert len(reports) == len(nodes) + 1 and all(x["errors"] == 0 for x in reports), [
        x for x in reports if x["errors"]
    ]

    again = write_tileset(store, tmp_path / "ts")
    assert again["files_written"] == 0 and again["nodes_built"] == 0
    touched = _commit(store, (3.0, 3.0), 2)
    assert len(touched) == 1
    third = write_tileset(TileStore.open(store.path, mode="r+"), tmp_path / "ts")
    # the tile's new bake is not in the store: its leaf is made once, then its ancestors, nothing else
    assert third["nodes_built"] == third["files_written"] == r["levels"]
    new = {
        n["extras"]["node"]: n["extras"]["version"]
        for n in _nodes(json.loads((tmp_path / "ts" / "tileset.json").read_text())["root"])
    }
    old = {n["extras"]["node"]: n["extras"]["version"] for n in nodes}
    changed = {k for k in new if new[k] != old[k]}
    leaf = LodNode(0, *next(iter(touched)))
    assert changed == {_ancestor(leaf, level).key for level in range(r["levels"])}
    # the files of this tileset and of the one before stay (a viewer that read it a moment ago finds them); a third
    # version of a node deletes its first
    assert _files(tmp_path / "ts") == _uris(ts) | _uris(_tileset(tmp_path / "ts"))
    _commit(store, (3.0, 3.0), 3)
    before = _tileset(tmp_path / "ts")
    write_tileset(TileStore.open(store.path, mode="r+"), tmp_path / "ts")
    assert _files(tmp_path / "ts") == _uris(before) | _uris(_tileset(tmp_path / "ts"))
    assert not _uris(ts) & _files(tmp_path / "ts") - _uris(before)


def _tileset(directory: Path) -> dict:
    return json.loads((directory / "tileset.json").read_text())


def _uris(ts: dict) -> set[str]:
    return {n["content"]["uri"] for n in _nodes(ts["root"])}


def _files(directory: Path) -> set[str]:
    return {str(p.relative_to(directory)) for p in directory.rglob("*.glb")}


def _ancestor(node: LodNode, level: int) -> LodNode:
    while node.level < level:
        node = node.parent()
    return node


def test_a_geodetic_map_lands_on_its_coordinates(london_plan_store):
    """Every map node of the London car park, through world and the root transform, is where OSM puts it."""
    plan, store, lonlat = london_plan_store
    T = root_transform(store)
    world = plan.to_world(geodetic_to_enu(lonlat, plan.origin_lonlat))
    ecef = np.column_stack([world, np.zeros(len(world)), np.ones(len(world))]) @ T.T
    back = _geodetic(ecef[:, :3])
    err_m = np.hypot((back[:, 0] - lonlat[:, 0]) * 111_320 * np.cos(np.radians(lonlat[:, 1])),
                     (back[:, 1] - lonlat[:, 1]) * 110_574)
    assert err_m.max() < 0.05 and np.abs(back[:, 2]).max() < 0.05


def _geodetic(ecef: np.ndarray) -> np.ndarray:
    """ECEF -> (lon, lat, height) degrees/metres on WGS84 (Bowring's iteration), independent of the export's code."""
    a, e2 = 6378137.0, 6.69437999014e-3
    x, y, z = ecef.T
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1 - e2))
    for _ in range(6):
        n = a / np.sqrt(1 - e2 * np.sin(lat) ** 2)
        h = p / np.cos(lat) - n
        lat = np.arctan2(z, p * (1 - e2 * n / (n + h)))
    return np.column_stack([np.degrees(lon), np.degrees(lat), h])


def test_origin_places_a_unitless_map_with_its_heading(fresh_store):
    store = fresh_store()
    T = root_transform(store, Origin(31.0, 121.0, 10.0, 90.0))
    p = _geodetic((np.array([[0, 0, 0, 1], [0, 100, 0, 1]]) @ T.T)[:, :3])
    assert p[0] == pytest.approx([121.0, 31.0, 10.0], abs=1e-6)
    # heading 90: the world's +y axis points east, so 100 m along it is 100 m east at the same latitude
    assert p[1, 1] == pytest.approx(31.0, abs=1e-6)
    assert (p[1, 0] - 121.0) * 111_320 * np.cos(np.radians(31.0)) == pytest.approx(100.0, abs=0.5)


@pytest.mark.parametrize("origin", ["1,2", "91,0,0", "0,0,nan", "a,b,c", "0,0,0,0,0"])
def test_a_bad_origin_is_refused(fresh_store, tmp_path, origin, capsys):
    code = main(["export", fresh_store().path, "--tileset", str(tmp_path / "ts"), "--origin", origin])
    assert code == 2 and "--origin" in capsys.readouterr().err and not (tmp_path / "ts" / "tileset.json").exists()


@pytest.fixture
def london_plan_store(fresh_store):
    from tests.conftest import LONDON

    store = fresh_store()
    import warnings

    from parkingtwin.params import MapParams

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plan = read_floorplan(LONDON, MapParams(level="1"))
    import xml.etree.ElementTree as ET

    lonlat = np.array([(float(n.get("lon")), float(n.get("lat"))) for n in ET.parse(LONDON).getroot().iter("node")
                       if n.get("lat")][:200])
    assert plan.origin_lonlat is not None and np.allclose(enu_to_geodetic(geodetic_to_enu(lonlat, plan.origin_lonlat),
                                                                          plan.origin_lonlat), lonlat, atol=1e-9)
    return plan, store, lonlat


@pytest.mark.parametrize("argv, flag", [
    (["export", "{store}", "--tileset", "{ts}", "--max-texture", "10"], "--max-texture"),
    (["export", "{store}", "--out", "{ts}/f.glb", "--origin", "1,2,3"], "--origin"),
    (["assemble", "{store}", "--origin", "1,2,3", "--out", "{ts}/f.glb"], "--origin"),
    (["assemble", "{store}"], "nothing to write"),
    (["view-tileset", "{ts}"], "holds no tileset.json"),
])
def test_tileset_commands_refuse_bad_flags_with_one_line(fresh_store, tmp_path, capsys, argv, flag):
    store = fresh_store().path
    (tmp_path / "ts").mkdir()
    code = main([a.format(store=store, ts=tmp_path / "ts") for a in argv])
    err = capsys.readouterr().err
    assert code == 2 and flag in err and len(err.strip().splitlines()) == 1
    assert not list((tmp_path / "ts").iterdir())  # nothing written

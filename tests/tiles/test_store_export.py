import json
import tomllib
from pathlib import Path

import numpy as np
import pytest
import trimesh

from parkingtwin.cli import main
from parkingtwin.params import Params, load_params
from parkingtwin.tiles import TileGrid, parse_tile_key, tile_key
from parkingtwin.tiles.build import assemble, draw_preview, export_store
from parkingtwin.tiles.formats import FORMATS
from parkingtwin.tiles.store import TileStore
from parkingtwin.tiles.tileset import Meshes, Textures, write_tileset


@pytest.fixture(scope="module")
def london_store(tmp_path_factory):
    import dataclasses
    import warnings

    from parkingtwin.params import MapParams
    from parkingtwin.tiles.build import build_geometry
    from tests.conftest import LONDON

    params = dataclasses.replace(Params(), map=MapParams(level="1"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return build_geometry(LONDON, tmp_path_factory.mktemp("london") / "twin.zarr", params)


def test_store_round_trip(london_store, tmp_path):
    store, summary, plan = london_store
    again = TileStore.open(store.path)
    assert again.tiles == store.tiles and len(again.tiles) == summary["tiles"]
    t = again.tiles[0]
    m, s = again.mesh(t), again.samples(t)
    assert m.faces.max() < len(m.vertices) and len(m.surface) == len(m.faces)
    assert s.floor_mask.shape == (800, 800) and s.n_floor > 0
    assert again.tsdf(t).shape == (160, 160)
    info = again.info()
    assert info["tiles"] == summary["tiles"] and info["vertices"] == summary["vertices"] and info["bytes_on_disk"] > 0
    assert again.attrs["map"]["level"] == "1" and again.attrs["params"]["map"]["level"] == "1"
    assert len(again.spaces()) == 34


def test_glb_is_y_up_and_loads_back(london_store, tmp_path):
    store, summary, plan = london_store
    out = tmp_path / "floor.glb"
    export_store(store, out)
    scene = trimesh.load(out, force="scene")
    lo, hi = scene.bounds
    g = store.attrs["params"]["geometry"]
    x0, y0, x1, y1 = plan.site.bounds
    assert lo[1] == pytest.approx(-g["slab_m"], abs=1e-4) and hi[1] == pytest.approx(g["storey_height_m"], abs=1e-4)
    assert lo[0] == pytest.approx(x0, abs=1e-3) and hi[0] == pytest.approx(x1, abs=1e-3)
    assert lo[2] == pytest.approx(-y1, abs=1e-3) and hi[2] == pytest.approx(-y0, abs=1e-3)
    assert any(isinstance(gm.visual, trimesh.visual.TextureVisuals) for gm in scene.geometry.values())
    # the ceiling is a part of its own, at the storey height, facing down and single-sided (a view from above sees
    # through it)
    ceilings = [gm for name, gm in scene.geometry.items() if name.endswith("_ceiling")]
    assert len(ceilings) == len(store.tiles)
    for gm in ceilings:
        assert np.allclose(gm.vertices[:, 1], g["storey_height_m"]) and (gm.face_normals[:, 1] < -0.999).all()
        assert not getattr(getattr(gm.visual, "material", None), "doubleSided", False)
    gltf = json.loads(_glb_json(out.read_bytes()))
    assert all(not m.get("doubleSided", False) for m in gltf["materials"])
    # a ceiling no frame has seen is coloured, not a 1 x 1 texture; every view that vertices or indices read says so
    images = [gm.visual.material.baseColorTexture for gm in scene.geometry.values()
              if isinstance(gm.visual, trimesh.visual.TextureVisuals)]
    assert images and min(min(im.size) for im in images) > 1
    used = {a["bufferView"] for a in gltf["accessors"]}
    assert all(gltf["bufferViews"][k].get("target") in (34962, 34963) for k in used)


def _glb_json(glb: bytes) -> str:
    """The JSON chunk of a GLB."""
    import struct

    length = struct.unpack_from("<I", glb, 12)[0]
    return glb[20:20 + length].decode()


def test_ply_holds_the_welded_floor(london_store, tmp_path):
    store, _, _ = london_store
    out = tmp_path / "floor.ply"
    export_store(store, out)
    m = trimesh.load(out, process=False)
    ref = assemble(store)
    assert len(m.vertices) == len(ref.vertices) and len(m.faces) == len(ref.faces)
    assert m.bounds[1][2] == pytest.approx(3.0, abs=1e-6)  # z-up


def test_tileset_boxes_hold_their_content(london_store, tmp_path):
    store, _, _ = london_store
    write_tileset(TileStore.open(store.path, "r+"), tmp_path / "ts", textures=Textures.JPEG, meshes=Meshes.PLAIN)
    ts = json.loads((tmp_path / "ts" / "tileset.json").read_text())
    assert ts["asset"]["version"] == "1.1" and ts["root"]["refine"] == "REPLACE"
    todo, leaves = [ts["root"]], 0
    while todo:
        node = todo.pop()
        todo += node.get("children", [])
        leaves += not node.get("children")
        path = tmp_path / "ts" / node["content"]["uri"]
        box = np.array(node["boundingVolume"]["box"])
        lo, hi = trimesh.load(path, force="scene").bounds
        # glTF y-up back to the tileset's z-up: (x, y, z) -> (x, -z, y)
        lo_z, hi_z = np.array([lo[0], -hi[2], lo[1]]), np.array([hi[0], -lo[2], hi[1]])
        c, h = box[:3], box[[3, 7, 11]]
        assert (lo_z >= c - h - 1e-3).all() and (hi_z <= c + h + 1e-3).all()
    assert leaves == len(store.tiles)


def test_preview_is_a_picture(london_store, tmp_path):
    import cv2

    store, _, _ = london_store
    img = cv2.imread(str(draw_preview(store, tmp_path / "p.png")))
    assert img is not None and img.std() > 10 and (img < 128).any()


def test_grid_keys_bounds_frustum():
    g = TileGrid(16.0, 10, 6)
    assert parse_tile_key(tile_key((3, 12))) == (3, 12) and g.bounds((2, 1)) == (32, 16, 48, 32)
    assert set(g.neighbours((0, 0))) == {(1, 0), (0, 1), (1, 1)}
    # a camera at (8, 8, 1.5) looking along +x (OpenCV: z forward -> world +x, y down -> world -z)
    T = np.eye(4)
    T[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    T[:3, 3] = (8, 8, 1.5)
    K = np.array([[500, 0, 320], [0, 500, 240], [0, 0, 1]], float)
    # 20 m ahead reaches x = 28; the 65 deg field of view spans y in [-4.8, 20.8] there and crosses y = 16 at x = 20.5
    assert set(g.in_frustum(T, K, 640, 480, 20.0)) == {(0, 0), (1, 0), (1, 1)}
    assert set(g.in_frustum(T, K, 640, 480, 30.0)) >= {(2, 0), (2, 1)}
    assert set(g.in_frustum(T, K, 640, 480, 20.0, existing={(1, 0), (5, 5)})) == {(1, 0)}


def test_every_export_format_writes_what_its_reader_opens(london_store, tmp_path):
    store, _, _ = london_store
    for suffix, fmt in FORMATS.items():
        out = tmp_path / f"floor{suffix.upper()}"  # the suffix's case does not matter
        got = export_store(store, out)
        assert Path(got["path"]) == out and got["bytes"] == out.stat().st_size > 1000, fmt.what
        mesh = trimesh.load(out, file_type=suffix[1:], force="mesh")
        assert len(mesh.faces) > 100


def test_cli_store_info_and_bad_export(london_store, tmp_path, capsys):
    store, _, _ = london_store
    assert main(["store", "info", store.path, "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["tiles"] == len(store.tiles)
    assert main(["export", store.path, "--out", str(tmp_path / "x.obj")]) == 2
    err = capsys.readouterr().err
    assert "unknown export format '.obj'" in err and "FILE.glb or FILE.ply" in err
    # every command that writes a floor asks the same table, before any work
    assert main(["assemble", store.path, "--out", str(tmp_path / "x.stl")]) == 2
    assert "unknown export format '.stl'" in capsys.readouterr().err
    assert main(["reconstruct", str(tmp_path / "no-such-dataset"), "--store", store.path, "--out",
                 str(tmp_path / "x")]) == 2
    assert "unknown export format '(no suffix)'" in capsys.readouterr().err
    assert not list(tmp_path.glob("x*"))
    assert main(["store", "info", str(tmp_path / "nothing")]) == 2
    assert "cannot open the tile store" in capsys.readouterr().err


def test_params_toml_round_trip(tmp_path, capsys):
    assert main(["params"]) == 0
    text = capsys.readouterr().out
    assert tomllib.loads(text)["geometry"]["voxel_m"] == 0.10
    f = tmp_path / "p.toml"
    f.write_text(text.replace("size_m = 16.0", "size_m = 32.0"))
    assert load_params(f).tiles.size_m == 32.0 and load_params(f).geometry == Params().geometry
    f.write_text("[geometry]\nvoxel = 0.1\n")
    assert main(["params", "--params", str(f)]) == 2
    assert "unknown parameter 'voxel'" in capsys.readouterr().err
    # every parameter is printed, an unset one as a comment that reads back as unset (camera_height_m was left out)
    import dataclasses

    for section in dataclasses.fields(Params):
        for field in dataclasses.fields(getattr(Params(), section.name)):
            assert f"{field.name} = " in text, (section.name, field.name)
    assert "# camera_height_m = (unset)" in text
    f.write_text(text)
    assert load_params(f) == Params()


def test_cli_geometry_json(tmp_path, capsys):
    from tests.conftest import LONDON

    out = tmp_path / "s.zarr"
    assert main(["geometry", str(LONDON), "--out", str(out), "--level", "0", "--tile-size", "32", "--json",
                 "--geojson", str(tmp_path / "p.geojson")]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in (
        "parking_spaces",
        "floor_area_m2",
        "slot_width_median_m",
        "tiles",
        "vertices",
        "faces",
        "seconds",
        "profile",
        "level",
    ):
        assert key in res
    assert res["profile"] == "lanelet2" and res["level"] == "0" and res["parking_spaces"] == 12
    assert TileStore.open(out).grid.size_m == 32.0
    gj = json.loads((tmp_path / "p.geojson").read_text())
    spaces = [f for f in gj["features"] if f["properties"]["kind"] == "parking_space"]
    assert len(spaces) == 12 and spaces[0]["properties"]["tags"]["subtype"] == "parking"
    assert any(f["properties"]["kind"] == "structure" for f in gj["features"])


def test_shipped_parameter_file_is_the_defaults():
    from pathlib import Path

    shipped = load_params(Path(__file__).resolve().parents[2] / "parkingtwin.toml")
    assert shipped == Params()
    assert shipped.dynamic.height_m == (0.5, 2.5) and shipped.weights.distance_m == 5.0


def test_assemble_every_must_be_positive(fresh_store, tmp_path, capsys):
    from parkingtwin.cli import main

    store = fresh_store()
    for flag in ("--every=-1", "--every=0", "--every=nan"):
        assert main(["assemble", str(store.path), "--out", str(tmp_path / "f.glb"), flag]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--every" in err[0] and "is not a number of minutes above 0" in err[0], err

"""The tileset in a real client: CesiumJS (npm) in headless Chromium loads more than one level, puts a geodetic map
where its coordinates say, and draws the floor."""

from __future__ import annotations

import shutil
import time
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from parkingtwin.osm import read_floorplan
from parkingtwin.osm.units import geodetic_to_enu
from parkingtwin.params import MapParams, Params
from parkingtwin.service.viewer import cesium_dir, serve_tileset
from parkingtwin.tiles.build import build_geometry
from parkingtwin.tiles.lod import LodNode
from parkingtwin.tiles.store import TileStore
from parkingtwin.tiles.tileset import Textures, content, parse_origin, write_tileset

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _lonlat(osm: Path, count: int = 40) -> np.ndarray:
    nodes = [(float(n.get("lon")), float(n.get("lat"))) for n in ET.parse(osm).getroot().iter("node") if n.get("lat")]
    return np.array(nodes[:: max(1, len(nodes) // count)])


def _tileset(osm: Path, out: Path, level: str | None) -> tuple[Path, np.ndarray, np.ndarray, TileStore]:
    import dataclasses

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        params = dataclasses.replace(Params(), map=MapParams(level=level))
        store, _, _ = build_geometry(osm, out / "twin.zarr", params)
        plan = read_floorplan(osm, params.map)
    assert plan.origin_lonlat is not None
    write_tileset(TileStore.open(store.path, "r+"), out / "ts")
    lonlat = _lonlat(osm)
    return out / "ts", lonlat, plan.to_world(geodetic_to_enu(lonlat, plan.origin_lonlat)), store


def _metres(a: dict, lon: float, lat: float) -> float:
    return float(np.hypot((a["lon"] - lon) * 111_320 * np.cos(np.radians(lat)), (a["lat"] - lat) * 110_574))


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    assert CHROMIUM, "Debian's chromium is needed (./install.sh installs it)"
    assert cesium_dir() is not None, "CesiumJS is needed (./install.sh installs it with npm)"
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM,
                              args=["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"])
        yield b
        b.close()


def _open(browser, directory: Path):
    httpd = serve_tileset(directory, port=0)
    page = browser.new_page(viewport={"width": 640, "height": 480})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"http://127.0.0.1:{httpd.server_address[1]}/?poll=0")
    page.wait_for_function(
        "window.parkingtwin && (window.parkingtwin.ready || window.parkingtwin.error)", timeout=180_000
    )
    assert page.evaluate("window.parkingtwin.error") is None and not errors, errors
    return httpd, page


def _settle(page, timeout_s: float = 180.0) -> list[str]:
    """Wait until Cesium has requested and loaded what the view needs; the content loaded so far. Settled: the same
    content for 1.5 s with nothing pending (on a loaded machine one quiet half second came before Cesium, after a
    camera move, had asked for the closer levels)."""
    t0 = time.monotonic()
    seen, quiet = -1, 0
    while time.monotonic() - t0 < timeout_s:
        page.wait_for_timeout(500)
        loaded = page.evaluate("window.parkingtwin.loaded")
        quiet = quiet + 1 if loaded and len(loaded) == seen and page.evaluate("window.parkingtwin.tilesLoaded()") else 0
        if quiet >= 3:
            return loaded
        seen = len(loaded)
    raise AssertionError(f"CesiumJS did not settle in {timeout_s} s: {page.evaluate('window.parkingtwin.loaded')}")


def test_cesium_loads_the_levels_of_a_geodetic_map_on_its_site(browser, tmp_path):
    from tests.conftest import LONDON

    directory, lonlat, world, store = _tileset(LONDON, tmp_path, "1")
    httpd, page = _open(browser, directory)
    try:
        first = _settle(page)
        assert first and all(u.startswith("lod/") for u in first), first  # from afar: coarser levels only
        shot = np.asarray(_png(page.screenshot()))
        floor = (np.abs(shot[..., :3].astype(int) - [32, 36, 40]).sum(-1) > 40) & (shot[..., :3].max(-1) > 60)
        assert floor.mean() > 0.05, "the screenshot does not show the floor"
        sphere = page.evaluate("window.parkingtwin.sphere")
        centre = lonlat.mean(0)
        assert _metres(sphere, *centre) < 0.5 * sphere["radius"]
        for (x, y), (lon, lat) in zip(world, lonlat, strict=False):  # every sampled map node, as the globe places it
            at = page.evaluate(f"window.parkingtwin.toGlobe({x}, {y}, 0)")
            assert _metres(at, lon, lat) < 1.0 and abs(at["height"]) < 1.0
        x0, y0, x1, y1 = store.grid.bounds(store.tiles[0])
        page.evaluate(f"window.parkingtwin.lookAt({(x0 + x1) / 2}, {(y0 + y1) / 2}, 6)")
        close = _settle(page)
        assert any(u.startswith("tiles/") for u in close), close  # close up: the leaves
        assert not page.evaluate("window.parkingtwin.failed")
    finally:
        page.close()
        httpd.shutdown()


def test_a_rotated_lanelet2_map_lands_within_a_metre(browser, tmp_path):
    from tests.osm.maps import lanelet2_lot

    path, _ = lanelet2_lot(tmp_path / "lot.osm", theta_deg=23.0, rows=2, per_row=8)
    directory, lonlat, world, _ = _tileset(path, tmp_path, None)
    httpd, page = _open(browser, directory)
    try:
        _settle(page)
        for (x, y), (lon, lat) in zip(world, lonlat, strict=False):
            at = page.evaluate(f"window.parkingtwin.toGlobe({x}, {y}, 0)")
            assert _metres(at, lon, lat) < 1.0
    finally:
        page.close()
        httpd.shutdown()


def test_the_icpark_floor_streams_by_levels(browser, icpark_store, tmp_path):
    """All 237 ICPARK tiles, placed by --origin: from afar the root alone (a small share of the flat tileset's
    bytes); close up, the leaves under the camera and nothing like all of them."""
    store, _, _ = icpark_store
    shutil.copytree(store.path, tmp_path / "twin.zarr")
    out = tmp_path / "ts"
    r = write_tileset(TileStore.open(tmp_path / "twin.zarr", "r+"), out, parse_origin("31.2304,121.4737,4,30"),
                      textures=Textures.JPEG)
    assert r["tiles"] == 237 and r["levels"] == 6 and r["root_bytes"] < 0.05 * r["leaf_bytes"]
    # the root: a small share of the leaves' faces, its floor closed (as much floor as they have, and more where
    # the footprints of what it drops were)
    twin = TileStore.open(tmp_path / "twin.zarr")  # the nodes as the store keeps them, before meshopt
    root = _faces_and_floor([content(twin, LodNode(5, 0, 0))])
    leaves = _faces_and_floor([content(twin, LodNode(0, *t)) for t in twin.tiles])
    assert root[0] < 0.2 * leaves[0] and root[1] >= leaves[1]
    httpd, page = _open(browser, out)
    try:
        first = _settle(page)
        assert first == ["lod/5_0_0_v1.glb"], first
        shot = np.asarray(_png(page.screenshot()))
        floor = (np.abs(shot[..., :3].astype(int) - [32, 36, 40]).sum(-1) > 40) & (shot[..., :3].max(-1) > 60)
        assert floor.mean() > 0.05, "the screenshot does not show the floor"
        sphere = page.evaluate("window.parkingtwin.sphere")
        assert _metres(sphere, 121.4737, 31.2304) < sphere["radius"]
        page.evaluate("window.parkingtwin.lookAt(120, 130, 8)")
        close = _settle(page, 120)
        leaves = [u for u in close if u.startswith("tiles/")]
        assert (
            leaves
            and len(leaves) < 40
            and len({u.split("/")[1].split("_")[0] for u in close if u.startswith("lod/")}) > 1
        )
        assert not page.evaluate("window.parkingtwin.failed")
    finally:
        page.close()
        httpd.shutdown()


def _faces_and_floor(glbs: list[bytes]) -> tuple[int, float]:
    """The faces of some GLBs and the area (m2) of their floor parts."""
    import io

    import trimesh

    faces, floor = 0, 0.0
    for glb in glbs:
        for name, g in trimesh.load(io.BytesIO(glb), file_type="glb", force="scene", process=False).geometry.items():
            faces += len(g.faces)
            floor += g.area if name.endswith("floor") else 0.0
    return faces, floor


def _png(data: bytes):
    import io

    from PIL import Image

    return Image.open(io.BytesIO(data)).convert("RGB")

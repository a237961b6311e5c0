"""Nothing sized for the demo lot: the fuser, the cache, bake and occupancy on the whole ICPARK floor (237 tiles: more
than an int8 run key holds) and on a lot cut into thousands of tiles, fusing real frames there."""

import warnings

import numpy as np
import pytest

from parkingtwin.params import Params, TileParams
from parkingtwin.sim import SimOptions, generate
from parkingtwin.tiles.build import bake_store, build_geometry
from parkingtwin.tiles.reconstruct import reconstruct
from parkingtwin.tiles.store import TileStore
from tests.conftest import ICPARK


def _build(map_path, out, params=Params()):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return build_geometry(map_path, out, params)[0]


@pytest.fixture(scope="module")
def icpark_tiny(tmp_path_factory):
    """A short sequence driven on the ICPARK map (the region preset's route start), at 320 x 180."""
    out = tmp_path_factory.mktemp("icpark") / "ds"
    generate("tiny", out, seed=5, frames=24, options=SimOptions(osm=ICPARK))
    return out


def test_icpark_floor_fuses_bakes_and_tracks_occupancy(icpark_tiny, tmp_path):
    store = _build(icpark_tiny / "map.osm", tmp_path / "s.zarr")
    assert len(store.tiles) == 237
    r = reconstruct(icpark_tiny, TileStore.open(store.path, "r+"))
    assert r["frames"] == 24 and r["pixels_per_frame"] > 1000
    store = TileStore.open(store.path, "r+")
    fused = [t for t in store.tiles if store.state_info(t)]
    # wall observations are sorted under run keys 237 + tile, past int8 (the overflow of the first try)
    assert fused and any(float(store.load_state(t).wall[0].sum()) > 0 for t in fused)
    baked = bake_store(store)
    assert sorted(baked) == sorted(fused) and store.dirty_tiles() == []
    assert all(store.read_baked(t)[1][:4] == b"glTF" for t in baked)
    snapshot, _ = store.read_occupancy()
    assert len(snapshot) == 1397 and r["occupancy"] and sum(r["occupancy"].values()) == 1397  # every space has a state


@pytest.mark.slow
def test_thousands_of_tiles(tmp_path):
    ds = tmp_path / "ds"
    generate("tiny", ds, seed=6, frames=1)
    params = Params(tiles=TileParams(size_m=0.5))  # the tiny lot cut into 2,160 half-metre tiles
    store = _build(ds / "map.osm", tmp_path / "s.zarr", params)
    assert len(store.tiles) > 2000
    r = reconstruct(ds, TileStore.open(store.path, "r+"), params=params)  # the frame fuses into hundreds of tiles
    store = TileStore.open(store.path, "r+")
    fused = [t for t in store.tiles if store.state_info(t)]
    assert r["frames"] == 1 and len(fused) > 100
    sample = fused[:: max(1, len(fused) // 20)]
    bake_store(store, tiles=sample)
    for t in sample:
        state = store.load_state(t)
        # weight of either tier (a tile a frame sees only at grazing angles holds the fallback tier's alone)
        assert state.frames >= 1 and float(state.floor.sum() + state.wall.sum() + state.ceiling.sum()) > 0
        assert store.baked_version(t) == state.version
    assert np.isfinite(r["peak_rss_mb"]) and len(store.read_occupancy()[0]) == len(store.spaces())

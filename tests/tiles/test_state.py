"""A tile's fusion state in the store: round trip, a store without a ceiling, replays, one writer per tile, frame
logs, a store at an fsspec URL."""

import pytest
from state_helpers import assert_same_colours, colours_of, frames_along, fuse_frames

from parkingtwin.tiles.bake import bake_tile
from parkingtwin.tiles.cache import TileCache
from parkingtwin.tiles.grid import tile_key
from parkingtwin.tiles.state import FrameLog
from parkingtwin.tiles.store import TileLocked, TileStore


def test_round_trip_versions_and_info(fresh_store):
    store = fresh_store()
    frames = frames_along(store, 6)
    with TileCache(store) as cache:
        fuse_frames(cache, frames)
    again = TileStore.open(store.path)
    info = again.info()
    touched = {t for _, _, u in frames for t in u}
    assert info["tiles_fused"] == len(touched) and set(info["versions"].values()) == {1}
    assert info["frames_fused"] == sum(len(u) for _, _, u in frames)
    t = next(iter(touched))
    s = again.load_state(t)
    assert s.version == 1 and s.frames == sum(t in u for _, _, u in frames)
    assert s.floor[0].sum() > 0 and s.ceiling[0].sum() > 0
    assert s.ceiling.shape == (s.floor.shape[0], again.ceiling_n ** 2) and again.ceiling_n > 0


def test_a_store_without_a_ceiling(tmp_path):
    """An open deck ([geometry] ceiling = false), as stores built before the ceiling read: no ceiling anywhere."""
    import dataclasses
    import warnings

    from parkingtwin.geometry import Surface
    from parkingtwin.params import MapParams, Params
    from parkingtwin.tiles.build import build_geometry
    from tests.conftest import LONDON

    params = dataclasses.replace(Params(), map=MapParams(level="1"))
    params = dataclasses.replace(params, geometry=dataclasses.replace(params.geometry, ceiling=False))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        store, _, _ = build_geometry(LONDON, tmp_path / "open.zarr", params)
    store = TileStore.open(store.path, "r+")
    assert store.ceiling_n == 0 and "ceiling_mask" not in store.root["geometry"]
    t = store.tiles[0]
    assert not (store.mesh(t).surface == Surface.CEILING).any() and store.samples(t).n_ceiling == 0
    frames = frames_along(store, 3)
    assert all(len(obs[Surface.CEILING][0]) == 0 for _, _, u in frames for obs in u.values())
    with TileCache(store) as cache:
        fuse_frames(cache, frames)
    fused = next(t for t in store.tiles if store.state_info(t))
    s = store.load_state(fused)
    assert s.ceiling.shape[1] == 0 and "ceiling" not in store.root[f"state/{tile_key(fused)}/v1"]
    assert Surface.CEILING not in bake_tile(store, fused, s).textures


def test_replayed_frame_changes_nothing(fresh_store):
    store = fresh_store()
    frames = frames_along(store, 4)
    with TileCache(store) as cache:
        fuse_frames(cache, frames)
    before = colours_of(store)
    versions = store.info()["versions"]
    with TileCache(store) as cache:
        robot, seq, update = frames[2]
        assert not any(cache.fuse(t, robot, seq, obs) for t, obs in update.items())
        assert cache.flush() == 0
    assert_same_colours(before, colours_of(store), tol=0)
    assert store.info()["versions"] == versions


def test_one_writer_per_tile(fresh_store):
    store = fresh_store()
    t = store.tiles[0]
    with store.lock(t):
        with pytest.raises(TileLocked, match="another writer holds this tile"):
            store.lock(t)
    store.lock(t).release()  # free again


def test_frame_log_ranges():
    log = FrameLog()
    for s in [1, 2, 3, 7, 9, 10]:
        log.add("a", s)
    log.add("b", 4)
    robots, rows = log.to_arrays()
    assert robots == ["a", "b"] and rows.tolist() == [[0, 1, 4], [0, 7, 8], [0, 9, 11], [1, 4, 5]]
    back = FrameLog.from_arrays(robots, rows)
    assert back.frames == log.frames and ("a", 8) not in back and ("a", 9) in back


def test_store_at_an_fsspec_url():
    import dataclasses
    import warnings

    from parkingtwin.params import MapParams, Params
    from parkingtwin.tiles.build import build_geometry
    from tests.conftest import LONDON

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        build_geometry(LONDON, "memory://twin.zarr", dataclasses.replace(Params(), map=MapParams(level="1")))
    store = TileStore.open("memory://twin.zarr", "r+")
    frames = frames_along(store, 3)
    with TileCache(store) as cache:
        fuse_frames(cache, frames)
    again = TileStore.open("memory://twin.zarr")
    assert set(again.info()["versions"].values()) == {1} and again.info()["bytes_on_disk"] > 10_000

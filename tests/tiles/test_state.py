"""The tile store's fusion state: round trip, order and split invariance, replays, locks, the cache, bake."""

import numpy as np
import pytest
import torch

from parkingtwin.errors import InputError
from parkingtwin.fusion import resolve
from parkingtwin.seams import SeamParams, seam_mask, seam_smooth
from parkingtwin.tiles.bake import bake_tile
from parkingtwin.tiles.build import bake_store, export_store
from parkingtwin.tiles.cache import TileCache
from parkingtwin.tiles.grid import tile_key
from parkingtwin.tiles.merge import merge_into
from parkingtwin.tiles.state import FrameLog
from parkingtwin.tiles.store import TileLocked, TileStore
from parkingtwin.tiles.synthetic import synthetic_update


def _frames(store, count=12, seed=0):
    """Synthetic updates along a line through the lot, as (robot, seq, {tile: observations})."""
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = 5.0, 5.0, store.grid.ni * store.grid.size_m - 5, store.grid.nj * store.grid.size_m - 5
    out = []
    for k in range(count):
        t = k / max(count - 1, 1)
        out.append((f"r{k % 2}", k, synthetic_update(store, np.array([x0 + t * (x1 - x0), y0 + t * (y1 - y0)]), rng,
                                                      per_tile=5000)))
    return out


def _fuse(cache, frames):
    for robot, seq, update in frames:
        for tile, obs in update.items():
            cache.fuse(tile, robot, seq, *obs)


def _colours(store):
    out = {}
    for t in store.tiles:
        s = store.load_state(t)
        out[t] = (resolve(s.floor)[0], resolve(s.wall)[0], resolve(s.floor, "A")[0], resolve(s.ceiling)[0])
    return out


def _assert_same(a, b, tol=1e-5):
    assert a.keys() == b.keys()
    for t in a:
        for x, y in zip(a[t], b[t], strict=False):
            assert torch.allclose(x, y, atol=tol), t


def test_round_trip_versions_and_info(fresh_store):
    store = fresh_store()
    frames = _frames(store, 6)
    with TileCache(store) as cache:
        _fuse(cache, frames)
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
    frames = _frames(store, 3)
    assert all(len(obs[4]) == 0 for _, _, u in frames for obs in u.values())
    with TileCache(store) as cache:
        _fuse(cache, frames)
    fused = next(t for t in store.tiles if store.state_info(t))
    s = store.load_state(fused)
    assert s.ceiling.shape[1] == 0 and "ceiling" not in store.root[f"state/{tile_key(fused)}/v1"]
    assert bake_tile(store, fused, s).ceiling is None


def test_frame_order_and_split_merge_give_the_same_colours(fresh_store):
    a, b, c, d = (fresh_store(n) for n in "abcd")
    frames = _frames(a, 12)
    with TileCache(a) as cache:
        _fuse(cache, frames)
    with TileCache(b) as cache:
        _fuse(cache, frames[::-1])
    with TileCache(c) as cache:
        _fuse(cache, frames[0::2])
    with TileCache(d) as cache:
        _fuse(cache, frames[1::2])
    assert merge_into(c, d) > 0
    ref = _colours(a)
    _assert_same(ref, _colours(b))
    _assert_same(ref, _colours(c))
    with pytest.raises(InputError, match="are in both stores"):
        merge_into(c, d)  # the same frames again would count twice


def test_replayed_frame_changes_nothing(fresh_store):
    store = fresh_store()
    frames = _frames(store, 4)
    with TileCache(store) as cache:
        _fuse(cache, frames)
    before = _colours(store)
    versions = store.info()["versions"]
    with TileCache(store) as cache:
        robot, seq, update = frames[2]
        assert not any(cache.fuse(t, robot, seq, *obs) for t, obs in update.items())
        assert cache.flush() == 0
    _assert_same(before, _colours(store), tol=0)
    assert store.info()["versions"] == versions


def test_one_writer_per_tile(fresh_store):
    store = fresh_store()
    t = store.tiles[0]
    with store.lock(t):
        with pytest.raises(TileLocked, match="another writer holds this tile"):
            store.lock(t)
    store.lock(t).release()  # free again


def test_cache_stays_within_budget_and_flushes_on_eviction(fresh_store):
    store = fresh_store()
    one_tile = store.load_state(store.tiles[0]).nbytes
    frames = _frames(store, 10)
    cache = TileCache(store, budget_mb=1.5 * one_tile / 2**20)
    peak = 0
    for robot, seq, update in frames:
        for tile, obs in update.items():
            cache.fuse(tile, robot, seq, *obs)
            peak = max(peak, cache.nbytes)
    assert cache.stats.evictions > 0 and cache.stats.flushes > 0
    assert peak <= 2 * one_tile
    cache.close()
    ref = fresh_store("ref")
    with TileCache(ref) as big:
        _fuse(big, frames)
    _assert_same(_colours(ref), _colours(store))


def test_checkpoints_in_a_committer_thread_match_inline_ones(fresh_store):
    """Evictions and flushes handed to a Committer: same colours, versions in order, every frame once."""
    from parkingtwin.tiles.committer import Committer

    store = fresh_store()
    one_tile = store.load_state(store.tiles[0]).nbytes
    frames = _frames(store, 10)
    committed = []
    committer = Committer(store, on_commit=lambda t, v, _state: committed.append((t, v)), max_pending=2)
    cache = TileCache(store, budget_mb=1.5 * one_tile / 2**20, committer=committer)
    for k, (robot, seq, update) in enumerate(frames):
        for tile, obs in update.items():
            cache.fuse(tile, robot, seq, *obs)
        if k % 3 == 2:
            cache.flush()
    cache.close()
    committer.close()
    assert cache.stats.evictions > 0
    for t in {t for t, _ in committed}:  # each tile's versions were written 1, 2, 3, ... in order
        assert [v for u, v in committed if u == t] == list(range(1, store.state_info(t)["version"] + 1))
    ref = fresh_store("ref")
    with TileCache(ref) as big:
        _fuse(big, frames)
    _assert_same(_colours(ref), _colours(store))
    for t in store.tiles:
        assert store.state_info(t).get("frames", 0) == ref.state_info(t).get("frames", 0)


def test_frame_log_ranges():
    log = FrameLog()
    for s in [1, 2, 3, 7, 9, 10]:
        log.add("a", s)
    log.add("b", 4)
    robots, rows = log.to_arrays()
    assert robots == ["a", "b"] and rows.tolist() == [[0, 1, 4], [0, 7, 8], [0, 9, 11], [1, 4, 5]]
    back = FrameLog.from_arrays(robots, rows)
    assert back.frames == log.frames and ("a", 8) not in back and ("a", 9) in back


def test_bake_colours_versions_and_dirty_tracking(fresh_store, tmp_path):
    import trimesh

    store = fresh_store()
    frames = _frames(store, 6)
    with TileCache(store) as cache:
        _fuse(cache, frames)
    dirty = store.dirty_tiles()
    assert dirty and {tile_key(t) for t in dirty} == set(store.info()["versions"])
    t = dirty[0]
    state = store.load_state(t)
    baked = bake_tile(store, t, state, seams=None)
    rgb, obs = resolve(state.floor)
    img = baked.floor[::-1].reshape(-1, 3)  # back to row v along +y
    expect = (rgb.clamp(0, 1) * 255 + 0.5).to(torch.uint8).numpy()
    assert np.array_equal(img[obs.numpy()], expect[obs.numpy()])
    assert baked.observed_floor == int(obs.sum())
    bake_store(store)
    assert store.dirty_tiles() == []
    version, glb = store.read_baked(t)
    assert version == state.version
    path = tmp_path / "t.glb"
    path.write_bytes(glb)
    scene = trimesh.load(path, force="scene")
    assert len(scene.geometry) >= 2
    # the whole floor exports with the fused colours
    info = export_store(store, tmp_path / "floor.glb")
    assert info["bytes"] > 0


def test_seam_smoothing_keeps_material_edges():
    torch.manual_seed(0)
    H = W = 60
    rgb = torch.full((H, W, 3), 0.5)
    rgb[:, 30:] = 0.53  # an illumination seam: a small step
    rgb[:, 30:] += 0.05 * torch.randn(H, W - 30, 1).expand(-1, -1, 3)  # with noise that makes its variance high
    rgb[20:26, :] = 0.95  # a painted line: a real material edge
    valid = torch.ones(H, W, dtype=torch.bool)
    p = SeamParams()
    mask = seam_mask(rgb, valid, p)
    assert mask[:, 31:].float().mean() > 0.5 and not mask[40:, :28].any()
    out = seam_smooth(rgb, valid, 0.02, p)
    noisy = slice(40, 60), slice(32, 60)
    assert out[noisy].std() < 0.85 * rgb[noisy].std()
    assert torch.allclose(out[22, 5:25], rgb[22, 5:25], atol=2 / 255)  # the line stays white
    assert torch.allclose(out[10, :28], rgb[10, :28])  # flat regions are untouched


def test_cli_info_merge_bake(fresh_store, capsys):
    import json

    from parkingtwin.cli import main

    a, b = fresh_store("a"), fresh_store("b")
    frames = _frames(a, 6)
    with TileCache(a) as cache:
        _fuse(cache, frames[:3])
    with TileCache(b) as cache:
        _fuse(cache, frames[3:])
    assert main(["store", "merge", a.path, b.path, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["tiles_merged"] > 0
    assert main(["store", "info", a.path, "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["frames_fused"] == sum(len(u) for _, _, u in frames)
    assert main(["bake", a.path, "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["tiles_baked"] == info["tiles_fused"]
    assert main(["store", "info", a.path]) == 0
    assert "tiles fused" in capsys.readouterr().out
    other = fresh_store("c")
    other.root.attrs["map"] = {**other.attrs["map"], "sha256": "0" * 64}
    assert main(["store", "merge", a.path, other.path]) == 2
    assert "not a store of the same lot" in capsys.readouterr().err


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
    frames = _frames(store, 3)
    with TileCache(store) as cache:
        _fuse(cache, frames)
    again = TileStore.open("memory://twin.zarr")
    assert set(again.info()["versions"].values()) == {1} and again.info()["bytes_on_disk"] is None

"""Bake: colours, versions and dirty tracking."""

import numpy as np
import torch
from state_helpers import frames_along, fuse_frames

from parkingtwin.fusion import resolve
from parkingtwin.tiles.bake import bake_tile
from parkingtwin.tiles.build import bake_store, export_store
from parkingtwin.tiles.cache import TileCache
from parkingtwin.tiles.grid import tile_key


def test_bake_colours_versions_and_dirty_tracking(fresh_store, tmp_path):
    import trimesh

    store = fresh_store()
    frames = frames_along(store, 6)
    with TileCache(store) as cache:
        fuse_frames(cache, frames)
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

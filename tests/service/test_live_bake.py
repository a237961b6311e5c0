"""The live twin, baked piece by piece from memory while frames arrive, is the twin a whole bake of the stored
state gives: every texel of every texture of every tile GLB the worker published, as a client holds it after the
texture-only updates."""

from __future__ import annotations

import io
import time

import numpy as np
import trimesh
import zenoh
from svc_helpers import frame_message, worker_in_process

from parkingtwin.datasets import IcparkDataset
from parkingtwin.geometry import Surface
from parkingtwin.service.keys import Keys
from parkingtwin.service.messages import decode_tile, patched_update
from parkingtwin.tiles.bake import bake_tile
from parkingtwin.tiles.grid import tile_key
from parkingtwin.tiles.store import TileStore

KEYS = Keys("demo", "B1")


def _textures(glb: bytes) -> dict[str, np.ndarray]:
    """Each textured part of a tile GLB: its name's last word (floor, ceiling, walls) -> (H, W, 3) uint8."""
    scene = trimesh.load(io.BytesIO(glb), file_type="glb", force="scene")
    out = {}
    for name, geom in scene.geometry.items():
        tex = getattr(getattr(geom.visual, "material", None), "baseColorTexture", None)
        if tex is not None:
            out[name.rsplit("_", 1)[-1]] = np.asarray(tex.convert("RGB"))
    return out


def test_the_live_twin_equals_a_whole_bake_of_the_stored_state(tiny_ds, tiny_store):
    ds = IcparkDataset(tiny_ds)
    path = tiny_store()
    last: dict[str, dict] = {}
    kinds = {"whole": 0, "textures": 0, "missed": 0}

    def take(sample: zenoh.Sample) -> None:  # as a client applies them: a texture-only update patches the last GLB
        u = decode_tile(sample.payload.to_bytes())
        kinds["textures" if "textures" in u else "whole"] += 1
        whole = patched_update(last.get(u["tile"]), u)
        kinds["missed"] += whole is None
        last[u["tile"]] = whole or last.get(u["tile"])

    with worker_in_process(path, status_every_s=0.5, texture="png") as (worker, cs, _):
        sub = cs.declare_subscriber(KEYS.tile("*"), take)
        for i in range(len(ds)):
            cs.put(KEYS.frames("r1"), frame_message(ds, i), congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(0.15)  # a robot's pace: bakes (a few hundred ms a tile) run while frames still arrive
        end = time.monotonic() + 60
        while worker.stats.fused + sum(worker.stats.rejects.values()) < len(ds) and time.monotonic() < end:
            time.sleep(0.1)
        assert worker.wait_baked(60)
        time.sleep(0.5)  # the last updates on their way to the subscriber
        live = worker.baker.live
        incremental, whole, inferred = live.incremental, live.whole, live.inferred
        sub.undeclare()
    assert worker.stats.fused == len(ds), worker.stats
    assert incremental > whole > 0  # most bakes were of a part of a tile
    # an incremental bake is sent as the changed parts' images alone, so is the inference that follows a bake (under
    # a label of its own), and none of them patched a version not seen
    assert inferred >= whole and kinds["textures"] == incremental + inferred, kinds
    assert kinds["whole"] == whole and kinds["missed"] == 0, kinds
    store = TileStore.open(path)
    assert store.dirty_tiles() == []
    fused = [t for t in store.tiles if store.state_info(t).get("frames", 0)]
    assert fused
    for t in fused:
        key = tile_key(t)
        version = int(store.state_info(t)["version"])
        assert last[key]["version"] == version and store.read_baked(t)[0] == version
        shown = _textures(last[key]["glb"])
        ref = bake_tile(store, t, store.load_state(t))  # the whole bake, neighbours' bands from the store
        for part, surface in (("floor", Surface.FLOOR), ("walls", Surface.WALL), ("ceiling", Surface.CEILING)):
            if surface not in ref.textures:
                continue
            expect = ref.textures[surface].image
            got = shown[part].astype(int)
            assert got.shape == expect.shape, (key, part)
            assert np.abs(got - expect.astype(int)).max() <= 1, (key, part, int(np.abs(got - expect).max()))


def test_a_bake_fallen_behind_holds_the_fuse_thread_and_the_status_says_so(tiny_ds, tiny_store, monkeypatch):
    """While a frame fused has waited ``bake_lag_s`` to be shown, the fuse thread takes no frame (they wait in the
    queue, where ``queue_s`` would bound them) and the status says the worker is behind; every frame is fused."""
    from parkingtwin.tiles.incremental import LiveBakes

    slow = LiveBakes.bake

    def bake(self, offer, infer=True):  # a bake four times a tiny tile's on this machine
        time.sleep(0.4)
        return slow(self, offer, infer)

    monkeypatch.setattr(LiveBakes, "bake", bake)
    ds = IcparkDataset(tiny_ds)
    states = set()
    with worker_in_process(tiny_store(), status_every_s=0.2, bake_lag_s=0.3, bake_every_s=0.1) as (worker, cs, _):
        for i in range(12):
            cs.put(KEYS.frames("r1"), frame_message(ds, i), congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(0.05)
        end = time.monotonic() + 120
        while worker.stats.fused < 12 and time.monotonic() < end:
            states.add(worker.status_message()["state"])
            time.sleep(0.05)
        assert worker.wait_baked(60)
        status = worker.status_message()
    assert worker.stats.fused == 12 and status["drops"] == {}, status
    assert status["fuse_held_s"] > 0.2 and "behind" in states, (status["fuse_held_s"], states)


def test_the_commits_and_the_robots_acks_do_not_wait_for_a_long_bake_round(tiny_ds, tiny_store, monkeypatch):
    """A bake round of minutes (four robots over the whole floor) once held every commit, and with them the robots'
    acks, so that the robots sent their frames again into a full queue: the commits follow ``commit_every_s``
    whatever the bake thread is doing."""
    import threading

    from parkingtwin.tiles.incremental import LiveBakes

    slow, hold = LiveBakes.bake, threading.Event()

    def bake(self, offer, infer=True):  # a round that lasts until the test lets it go
        hold.wait(60)
        return slow(self, offer, infer)

    monkeypatch.setattr(LiveBakes, "bake", bake)
    ds = IcparkDataset(tiny_ds)
    with worker_in_process(tiny_store(), status_every_s=0.5, bake_every_s=0.05) as (worker, cs, _):
        try:
            for i in range(6):
                cs.put(KEYS.frames("r1"), frame_message(ds, i), congestion_control=zenoh.CongestionControl.BLOCK)
            end = time.monotonic() + 60
            settled = []
            while time.monotonic() < end and settled != [0, 6]:
                time.sleep(0.05)
                settled = worker.durable.acks("r1")["settled"].get("0", [])
            assert worker.stats.fused == 6 and settled == [0, 6], (worker.stats.fused, settled)
            assert worker.baker.busy and worker.baker.bakes == 0  # ... while the first round still bakes
            assert sum(worker.store.state_info(t).get("frames", 0) > 0 for t in worker.store.tiles) > 0
        finally:
            hold.set()
        assert worker.wait_baked(60)

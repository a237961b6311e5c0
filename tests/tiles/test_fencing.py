"""Fencing: every take of a shard range is a new epoch, and a commit under an epoch that has a successor is refused
(a worker cut off from the others but not from the store stops writing), on a folder and on object storage."""

import threading
import time
import warnings

import pytest

from parkingtwin.params import Params
from parkingtwin.tiles.build import build_geometry
from parkingtwin.tiles.committer import Committer
from parkingtwin.tiles.store import Fenced, TileStore


@pytest.fixture(params=["folder", "s3"])
def store_path(request, tiny, tmp_path):
    """A fresh static store of the tiny lot: in a folder, or in a bucket of the local S3 server."""
    path = str(tmp_path / "twin.zarr") if request.param == "folder" else \
        f"{request.getfixturevalue('s3_bucket')}/twin.zarr"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        build_geometry(tiny / "map.osm", path, Params())
    return path


def test_epochs_are_taken_once_each_in_order(store_path):
    store = TileStore.open(store_path, "r+")
    assert [store.new_epoch("0of2") for _ in range(3)] == [1, 2, 3]
    assert store.new_epoch("1of2") == 1  # each range counts its own
    got: list[int] = []
    threads = [threading.Thread(target=lambda: got.append(TileStore.open(store_path, "r+").new_epoch("0of2")))
               for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(got) == [4, 5, 6, 7, 8, 9]  # six writers at once: six epochs, none twice
    with pytest.raises(ValueError):
        store.new_epoch("../x")


def test_a_cut_off_owners_commit_is_refused_and_writes_nothing(store_path):
    old, new = TileStore.open(store_path, "r+"), TileStore.open(store_path, "r+")
    tile = old.tiles[0]
    e1 = old.new_epoch("0of2")
    s_old = old.load_state(tile)
    s_old.floor += 1.0
    assert old.commit_state(s_old, ("0of2", e1)) == 1
    e2 = new.new_epoch("0of2")  # the range taken over while the old owner still runs
    s_old.floor += 1.0
    with pytest.raises(Fenced, match="taken over"):
        old.commit_state(s_old, ("0of2", e1))
    got = TileStore.open(store_path).load_state(tile)
    assert got.version == 1 and float(got.floor.max()) == 1.0  # the late commit wrote nothing
    s_new = new.load_state(tile)
    s_new.floor += 5.0
    assert new.commit_state(s_new, ("0of2", e2)) == 2
    assert TileStore.open(store_path).state_info(tile)["epoch"] == ["0of2", e2]


def test_a_cut_off_owners_bake_is_refused_too(store_path):
    old, new = TileStore.open(store_path, "r+"), TileStore.open(store_path, "r+")
    tile = old.tiles[0]
    e1 = old.new_epoch("0of2")
    old.write_baked(tile, 1, b"glTF-old", ("0of2", e1))
    new.new_epoch("0of2")
    with pytest.raises(Fenced, match="taken over"):
        old.write_baked(tile, 2, b"glTF-late", ("0of2", e1))
    assert TileStore.open(store_path).read_baked(tile) == (1, b"glTF-old")


def test_the_committer_drops_a_fenced_snapshot_and_says_so(store_path):
    store = TileStore.open(store_path, "r+")
    tile = store.tiles[0]
    epoch = store.new_epoch("0of1")
    told = []
    committer = Committer(store, fence_of=lambda t: ("0of1", epoch), on_fenced=lambda t, exc: told.append(t),
                          backoff_s=(0.05, 0.1))
    TileStore.open(store_path, "r+").new_epoch("0of1")  # another worker takes the range
    state = store.load_state(tile)
    state.floor += 1.0
    state.dirty = True
    committer.submit(state)
    assert committer.drain(10)
    assert told == [tile] and tile in committer.fenced and committer.failures == 0
    time.sleep(0.2)
    assert committer.idle() and int(TileStore.open(store_path).state_info(tile).get("version", 0)) == 0
    committer.close()


def test_a_snapshot_keeps_the_fence_it_was_taken_under(store_path):
    """A worker fenced off a range queues a snapshot, then takes the range back (a newer epoch): the snapshot is
    refused under its own, older epoch, never written under the new one, and no reload takes it for the tile."""
    store = TileStore.open(store_path, "r+")
    tile = store.tiles[0]
    held = {"epoch": store.new_epoch("0of1")}
    TileStore.open(store_path, "r+").new_epoch("0of1")  # another worker took the range
    told, gate = [], threading.Event()
    committer = Committer(store, fence_of=lambda t: ("0of1", held["epoch"]), on_fenced=lambda t, exc: told.append(t),
                          backoff_s=(0.05, 0.1))
    real = store.commit_state
    store.commit_state = lambda *a, **k: (gate.wait(10), real(*a, **k))[1]  # held back until the range is taken
    state = store.load_state(tile)
    state.floor += 1.0
    state.dirty = True
    committer.submit(state)
    held["epoch"] = store.new_epoch("0of1")  # this worker takes the range back
    assert committer.pending(tile) is None  # a reload reads the store, not the stale snapshot
    gate.set()
    assert committer.drain(10) and told == [tile]
    assert int(TileStore.open(store_path).state_info(tile).get("version", 0)) == 0
    committer.close()

"""The store's contract, in the manner of zarr-python's ``StoreTests``: one class of tests every backend passes, run
on a local folder (``flock`` locks), zarr on fsspec's in-memory filesystem (``memory://``: claims) and a bucket of a
local S3 server (moto, its own process: claims). What a backend must give: a round trip of every state exactly, a
stale writer refused and nothing written, fencing, baked GLBs, a store gone said so, a dead writer's claim dropped."""

from __future__ import annotations

import shutil
import uuid
import warnings
from pathlib import Path

import fsspec
import pytest
import torch

from parkingtwin.errors import InputError
from parkingtwin.params import Params
from parkingtwin.tiles.build import build_geometry
from parkingtwin.tiles.commits import ClaimBackend, FlockBackend
from parkingtwin.tiles.grid import tile_key
from parkingtwin.tiles.store import CommitLost, Fenced, StoreGone, TileLocked, TileStore


def _fused(store: TileStore, tile, seed: int, robot: str = "r1", seqs: range = range(3)):
    """The tile's committed state with random sums added and ``seqs`` of ``robot`` logged."""
    s = store.load_state(tile)
    g = torch.Generator().manual_seed(seed)
    for acc in (s.floor, s.wall, s.ceiling):
        acc += torch.rand(acc.shape, generator=g)
    for k in seqs:
        s.log.add(robot, k)
    s.dirty = s.unsaved = True
    return s


class StoreContract:
    """Subclasses give ``path`` (a fresh, built store) and ``remove_store``; every test here runs on each."""

    backend: type

    def remove_store(self, path: str) -> None:
        raise NotImplementedError

    def test_the_backend_is_the_one_for_the_place(self, path):
        assert isinstance(TileStore.open(path, "r+").commits, self.backend)

    def test_a_new_store_opens_empty(self, path):
        store = TileStore.open(path)
        assert store.tiles and all(store.state_info(t).get("version", 0) == 0 for t in store.tiles)
        assert store.baked_version(store.tiles[0]) == 0
        with pytest.raises(InputError):
            TileStore.open(path.rstrip("/") + "-missing", "r")

    def test_a_commit_round_trips_exactly(self, path):
        store = TileStore.open(path, "r+")
        t = store.tiles[0]
        s = _fused(store, t, 1)
        floor, wall, ceiling, log = s.floor.clone(), s.wall.clone(), s.ceiling.clone(), s.log
        with store.lock(t):
            v = store.commit_state(s)
        back = TileStore.open(path).load_state(t)
        assert v >= 1 and back.version == v and back.committed == v and back.log == log
        assert torch.equal(back.floor, floor) and torch.equal(back.wall, wall) and torch.equal(back.ceiling, ceiling)
        assert TileStore.open(path).state_info(t)["frames"] == 3

    def test_a_stale_writer_is_refused_and_writes_nothing(self, path):
        a, b = TileStore.open(path, "r+"), TileStore.open(path, "r+")
        t = a.tiles[0]
        stale = _fused(b, t, 2, robot="b")  # read at version 0
        with a.lock(t):
            va = a.commit_state(_fused(a, t, 3))
        with pytest.raises(CommitLost):
            with b.lock(t):
                b.commit_state(stale)
        now = TileStore.open(path).load_state(t)
        assert now.version == va and ("b", 0) not in now.log

    def test_two_writers_of_a_tile_never_both_commit_from_one_version(self, path):
        a, b = TileStore.open(path, "r+"), TileStore.open(path, "r+")
        t = a.tiles[0]
        sa, sb = _fused(a, t, 4, robot="a"), _fused(b, t, 5, robot="b")  # both from version 0
        lock = a.lock(t)
        try:
            try:
                with b.lock(t):  # a folder: the second writer cannot even hold the tile
                    b.commits.claim(tile_key(t), 1)  # object storage: b is mid-commit, holding version 1
                    with pytest.raises(CommitLost):
                        a.commit_state(sa)
                    b.commit_state(sb)
            except TileLocked as exc:
                assert not isinstance(exc, CommitLost)
                a.commit_state(sa)
        finally:
            lock.release()
        log = TileStore.open(path).load_state(t).log
        assert (("a", 0) in log) != (("b", 0) in log)

    def test_a_commit_retried_after_its_clean_up_failed_is_recognised_as_landed(self, path, monkeypatch):
        store = TileStore.open(path, "r+")
        t = store.tiles[0]
        with store.lock(t):
            store.commit_state(_fused(store, t, 8))
            s = _fused(store, t, 9, seqs=range(3, 6))
            done = store.commits.committed

            def read_only_now(key, claim):  # the disk turns read-only just after the commit point
                monkeypatch.setattr(store.commits, "committed", done)
                raise OSError(30, "Read-only file system")

            monkeypatch.setattr(store.commits, "committed", read_only_now)
            with pytest.raises(OSError):
                store.commit_state(s)
            v = store.commit_state(s)  # the committer's retry: the same snapshot
        back = TileStore.open(path).load_state(t)
        assert back.version == v == s.committed and back.log == s.log
        other = TileStore.open(path, "r+")  # another writer's copy from the version before is still refused
        stale = _fused(other, t, 10)
        stale.committed, stale.version = v - 1, v - 1
        with pytest.raises(CommitLost):
            with other.lock(t):
                other.commit_state(stale)

    def test_a_commit_under_a_taken_over_epoch_is_fenced(self, path):
        a, b = TileStore.open(path, "r+"), TileStore.open(path, "r+")
        t = a.tiles[0]
        old = a.new_epoch("0of1")
        assert b.new_epoch("0of1") == old + 1
        with pytest.raises(Fenced):
            with a.lock(t):
                a.commit_state(_fused(a, t, 6), fence=("0of1", old))
        assert TileStore.open(path).state_info(t).get("version", 0) == 0
        with b.lock(t):
            assert b.commit_state(_fused(b, t, 7), fence=("0of1", old + 1)) >= 1

    def test_baked_glbs_are_kept_per_version(self, path):
        store = TileStore.open(path, "r+")
        t = store.tiles[0]
        store.write_baked(t, 3, b"glTF-three")
        assert store.baked_version(t) == 3 and store.read_baked(t) == (3, b"glTF-three")
        store.write_baked(t, 5, b"glTF-five")
        assert TileStore.open(path).read_baked(t) == (5, b"glTF-five")
        store.delete_baked(t)
        assert store.baked_version(t) == 0 and store.read_baked(t) is None

    def test_a_dead_writers_claim_is_dropped_by_the_next_owner(self, path):
        dead, heir = TileStore.open(path, "r+"), TileStore.open(path, "r+")
        t = dead.tiles[0]
        dead.commits.claim(tile_key(t), 1)  # ... and the writer died before its commit point
        released = heir.release_claims(t)
        assert released == (1 if isinstance(heir.commits, ClaimBackend) else 0)
        with heir.lock(t):
            assert heir.commit_state(_fused(heir, t, 8)) >= 1

    def test_a_store_gone_is_said_and_not_written(self, path):
        store = TileStore.open(path, "r+")
        t = store.tiles[0]
        s = _fused(store, t, 9)
        store.check_present()
        self.remove_store(path)
        with pytest.raises(StoreGone):
            store.check_present()
        with pytest.raises(StoreGone):
            store.commit_state(s)


def _build(path: str, tiny) -> str:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        build_geometry(tiny / "map.osm", path, Params())
    return path


@pytest.fixture(scope="module")
def built(tiny, tmp_path_factory) -> Path:
    """The tiny lot's static store, built once; each test gets a copy."""
    return Path(_build(str(tmp_path_factory.mktemp("contract") / "twin.zarr"), tiny))


def _copy_to(src: Path, url: str) -> str:
    fs, root = fsspec.core.url_to_fs(url)
    fs.put(str(src), root, recursive=True)
    return url


class TestFolder(StoreContract):
    backend = FlockBackend

    @pytest.fixture
    def path(self, built, tmp_path) -> str:
        shutil.copytree(built, tmp_path / "twin.zarr")
        return str(tmp_path / "twin.zarr")

    def remove_store(self, path: str) -> None:
        shutil.rmtree(path)


class TestMemory(StoreContract):
    backend = ClaimBackend

    @pytest.fixture
    def path(self, built) -> str:
        return _copy_to(built, f"memory://contract-{uuid.uuid4().hex}/twin.zarr")

    def remove_store(self, path: str) -> None:
        fs, root = fsspec.core.url_to_fs(path)
        fs.rm(root, recursive=True)


class TestS3(StoreContract):
    backend = ClaimBackend

    @pytest.fixture
    def path(self, built, s3_bucket) -> str:
        return _copy_to(built, f"{s3_bucket}/twin.zarr")

    def remove_store(self, path: str) -> None:
        fs, root = fsspec.core.url_to_fs(path)
        fs.rm(root, recursive=True)
        fs.invalidate_cache()

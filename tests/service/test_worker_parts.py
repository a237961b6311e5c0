"""The worker's parts, each without the others: the per-frame chain (service/ingest.py) and its ledger with no zenoh
session, the checkpoints handing what ingest fused to a bake thread, a takeover by the ownership (its shard
registry stood in for: that one is zenoh's), the frames callback's admission, and the load state."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from svc_helpers import frame_message

from parkingtwin.datasets import IcparkDataset
from parkingtwin.params import Params, RegistrationParams
from parkingtwin.service.baker import BakeHooks, Baker
from parkingtwin.service.checkpoints import Checkpoints
from parkingtwin.service.inbox import FairInbox
from parkingtwin.service.ingest import Ingest
from parkingtwin.service.keys import Keys
from parkingtwin.service.ledger import Ledger
from parkingtwin.service.messages import FrameHeader, FrameLimits, Load, Reason, encode_frame
from parkingtwin.service.status import load_state
from parkingtwin.service.trajectories import Trajectories
from parkingtwin.tiles.cache import TileCache
from parkingtwin.tiles.committer import Committer
from parkingtwin.tiles.fuser import FrameFuser
from parkingtwin.tiles.store import TileStore

KEYS = Keys("demo", "B1")


@pytest.fixture
def parts(tiny_store):
    """(ingest, ledger, cache, committer, store) on a copy of the tiny store; no zenoh anywhere."""
    store = TileStore.open(tiny_store(), "r+")
    p = Params(registration=RegistrationParams(enabled=False))
    ledger, inbox = Ledger(8), FairInbox(8, 2**26, 8)
    committer = Committer(store, max_pending=4)
    cache = TileCache(store, 512, "cpu", committer=committer)
    fuser = FrameFuser(store, cache, p.dynamic, p.weights, fusion=p.fusion, exposure=p.exposure,
                       registration=p.registration)
    ingest = Ingest(store, fuser, KEYS, ledger, inbox, Trajectories(100, 0.1, 8), p.service)
    yield ingest, ledger, cache, committer, store
    committer.close()


def test_ingest_fuses_a_frame_and_counts_it_without_a_session(parts, tiny_ds):
    ingest, ledger, cache, _, _ = parts
    heard = []
    ingest.on_handled = lambda robot, seq: heard.append((robot, seq))
    assert ingest.handle(1.0, KEYS.frames("r1"), frame_message(IcparkDataset(tiny_ds), 3))
    assert ledger.stats.fused == 1 and ("r1", 3) in ingest.session_log and heard == [("r1", 3)]
    assert ledger.pending and set(ledger.pending) == cache.dirty  # the tiles fused, waiting for their checkpoint
    r = ledger.robots["r1"]
    assert r["frames"] == 1 and r["seq"] == 3
    T = IcparkDataset(tiny_ds).frame(3).T_wc
    assert abs(r["x"] - T[0, 3]) < 1e-3 and abs(r["y"] - T[1, 3]) < 1e-3


def test_ingest_refusals_are_counted_by_reason(parts, tiny_ds):
    ingest, ledger, cache, _, _ = parts
    key, ds = KEYS.frames("r1"), IcparkDataset(tiny_ds)
    assert ingest.handle(1.0, key, frame_message(ds, 0))
    assert not ingest.handle(1.0, key, frame_message(ds, 0))  # the same frame again
    assert not ingest.handle(1.0, KEYS.frames("r2"), frame_message(ds, 1, robot="r1"))  # another robot's key
    f = ds.frame(2)
    far = f.T_wc.copy()
    far[0, 3] += 1e4
    off = encode_frame(FrameHeader("demo", "B1", "r1", 2), far, ds.K, f.rgb, (f.depth * 1000).astype(np.uint16))
    assert not ingest.handle(1.0, key, off)
    other = encode_frame(FrameHeader("demo", "B2", "r1", 4), f.T_wc, ds.K, f.rgb, (f.depth * 1000).astype(np.uint16))
    assert not ingest.handle(1.0, key, other)
    ingest.handle_safe((1.0, key, b"\x00not msgpack"))
    rejects = ledger.stats.rejects
    assert rejects[Reason.DUPLICATE] == 1 and rejects[Reason.ROBOT_MISMATCH] == 1
    assert rejects[Reason.POSE_OUTSIDE_MAP] == 1 and rejects[Reason.WRONG_FLOOR] == 1
    assert sum(rejects.values()) == 5 and ledger.stats.fused == 1
    assert "r1" not in ledger.robots or ledger.robots["r1"]["frames"] == 1


def test_a_robot_not_allowed_is_refused(parts, tiny_ds):
    ingest, ledger, _, _, _ = parts
    ingest.allowed = frozenset({"r2"})
    assert not ingest.handle(1.0, KEYS.frames("r1"), frame_message(IcparkDataset(tiny_ds), 0))
    assert ledger.stats.rejects[Reason.UNKNOWN_ROBOT] == 1 and not ledger.pending


def test_checkpoints_hand_what_ingest_fused_to_the_bake_and_commit_it(parts, tiny_ds):
    ingest, ledger, cache, committer, store = parts
    published = []
    baker = Baker(store, lambda tile, version, bake, frames: published.append((tile, version, frames)),
                  hooks=BakeHooks(live=lambda tile: cache.tiles.get(tile)))
    checkpoints = Checkpoints(store, cache, committer, baker, ledger, ingest)
    marks = []
    checkpoints.on_mark = lambda: marks.append(ledger.stats.fused)
    baker.start()
    try:
        for i in range(4):
            assert ingest.handle(1.0, KEYS.frames("r1"), frame_message(IcparkDataset(tiny_ds), i))
        fused = set(ledger.pending)
        handed = checkpoints.checkpoint(commit=True)
        assert fused <= set(handed) and not ledger.pending and not cache.dirty
        assert marks == [4]  # marked once, at the committing checkpoint, after the four frames
        assert checkpoints.bakes_done(60)
    finally:
        baker.close()
    assert {t for t, _, _ in published} >= fused and all(v > 0 for _, v, _ in published)
    assert all(store.state_info(t).get("frames", 0) > 0 for t in fused)  # committed, not only baked


def test_a_commit_round_never_makes_the_fuse_thread_wait_for_the_disk(parts, tiny_ds, monkeypatch):
    """On the whole floor a commit round is 40 tiles of 26 MB: handed to the committer as it has room, one turn of
    the serving loop at a time, not all at once with the fuse thread waiting (10 to 20 s a round)."""
    ingest, ledger, cache, _, store = parts
    slow, stuck = store.commit_state, threading.Event()

    def commit_state(state, *fence):  # a disk that holds every write until the test lets it go
        stuck.wait(60)
        return slow(state, *fence)

    monkeypatch.setattr(store, "commit_state", commit_state)
    committer = Committer(store, max_pending=1)
    cache.committer = committer
    checkpoints = Checkpoints(store, cache, committer, None, ledger, ingest)
    try:
        for i in range(6):
            assert ingest.handle(1.0, KEYS.frames("r1"), frame_message(IcparkDataset(tiny_ds), i))
        tiles = [t for t, state in cache.tiles.items() if state.unsaved]
        assert len(tiles) >= 2
        checkpoints.commit()  # returns with the disk holding the first write: it did not wait for it
        assert checkpoints.committing and committer.commits == 0  # one handed over, the rest later
        for _ in range(5):
            checkpoints.commit_some()  # a turn of the serving loop: no room while the write is held
        assert checkpoints.committing and committer.commits == 0
        stuck.set()
        turns = 0
        while checkpoints.committing:
            checkpoints.commit_some()
            turns += 1
            time.sleep(0.01)
        assert turns >= 1 and committer.drain(30)
        assert all(store.state_info(t).get("frames", 0) == cache.tiles[t].frames for t in tiles)  # all committed
    finally:
        stuck.set()
        committer.close()


def test_a_taken_tile_left_with_a_stray_bake_is_baked_and_committed_again(parts, tiny_ds):
    """The last owner stored a bake and was fenced off before its commit: the taker bakes and commits the tile again,
    under a label above the stray one, and the tile's bake is of its committed state once more."""
    ingest, ledger, cache, committer, store = parts
    baker = Baker(store, lambda *a: None, hooks=BakeHooks(live=lambda tile: cache.tiles.get(tile)))
    checkpoints = Checkpoints(store, cache, committer, baker, ledger, ingest)
    baker.start()
    try:
        assert ingest.handle(1.0, KEYS.frames("r1"), frame_message(IcparkDataset(tiny_ds), 0))
        fused = sorted(ledger.pending)
        checkpoints.checkpoint(commit=True)
        assert checkpoints.bakes_done(60) and committer.drain(60)
        baker.stored.write(everything=True)
        assert store.dirty_tiles() == []
        stray = fused[0]
        label = int(store.state_info(stray)["version"]) + 5
        store.write_baked(stray, label, b"glTF-stray")  # the fenced owner's last bake, its commit refused
        cache.forget(fused)  # (a takeover reloads the range from the store)
        assert store.dirty_tiles() == [stray] and checkpoints.heal_bakes(fused) == [stray]
        checkpoints.checkpoint(commit=True)
        assert checkpoints.bakes_done(60) and committer.drain(60)
        baker.stored.write(everything=True)
    finally:
        baker.close()
    assert store.dirty_tiles() == [] and int(store.state_info(stray)["version"]) > label


def test_the_load_state_follows_drops_and_the_queue(parts):
    _, ledger, _, _, _ = parts
    inbox = FairInbox(10, 2**20, 4)
    with ledger.lock:
        assert load_state(ledger, inbox, False, 100.0) is Load.NORMAL
        assert load_state(ledger, inbox, True, 100.0) is Load.SHEDDING
    ledger.dropped("r1", "queue_full", 95.0)
    with ledger.lock:
        assert load_state(ledger, inbox, False, 100.0) is Load.SHEDDING
        assert load_state(ledger, inbox, False, 106.0) is Load.NORMAL
    for k in range(5):
        inbox.put("r1", 10, lambda k=k: k)
    with ledger.lock:
        assert load_state(ledger, inbox, False, 200.0) is Load.BEHIND
    assert ledger.robots["r1"]["dropped"] == 1


class _Ranges:
    """Stands in for service/shards.py's zenoh-bound registry: range 1 of two, orphaned, holds ``tiles``."""

    def __init__(self, tiles):
        self.ranges, self.tiles, self.takeovers, self.pruned = {1: list(tiles)}, frozenset(), [], 0
        self.peers = {}  # peer -> range -> its Settled
        self.lock, self.owned = threading.Lock(), set()

    def take(self, r):
        self.owned.add(r)
        self.tiles = frozenset(self.ranges[r])
        return self.ranges[r]

    def poll(self):
        return [(1, "gone-worker", 0.7)] if not self.tiles else []

    def prune(self, replay, mine):
        self.pruned += 1

    def lacking(self):
        return dict(self.peers)

    def status(self):
        return {"owned": [1] if self.tiles else []}


def test_a_takeover_fuses_the_kept_frames_into_the_range_taken(parts, tiny_ds):
    from parkingtwin.service.ownership import Ownership
    from parkingtwin.service.shards import ReplayBuffer

    ingest, ledger, cache, committer, store = parts
    ds = IcparkDataset(tiny_ds)
    kept = [frame_message(ds, i) for i in range(3)]
    assert ingest.handle(1.0, KEYS.frames("r1"), kept[0])  # every tile, before the split: one fused already
    seen = sorted(set(ledger.pending))
    ranges, taken = _Ranges(seen), []
    replay = ReplayBuffer(2**28)
    for i, data in enumerate(kept):
        replay.add(1.0, KEYS.frames("r1"), "r1", i, data)
    own = Ownership(ranges, replay, store, ingest, Checkpoints(store, cache, committer, None, ledger, ingest),
                    committer, ledger, lambda r, tiles: taken.append((r, list(tiles))))
    own.round()
    assert taken == [(1, seen)] and ranges.pruned == 1
    record = ranges.takeovers[0]
    assert record["range"] == 1 and record["from"] == "gone-worker" and record["tiles"] == len(seen)
    assert record["frames_fused_again"] >= 1  # frames 1 and 2; frame 0 each tile's log holds already
    frames = {t: cache.tiles[t].frames for t in seen}
    assert all(n <= 3 for n in frames.values()) and max(frames.values()) >= 2
    assert own.status()["shard"]["replay_frames"] == 3


def test_kept_frames_a_peer_lacks_are_handed_to_it_once_each(parts, tiny_ds):
    """After a partition a peer's status says which frames it holds: the kept frames it lacks (a gap below its newest
    one included) are offered to it once they are ``after_s`` old, each again only after ``again_s``; a peer that
    holds them is offered none. The receiver counts an offer of a frame it handled already as known, not a reject."""
    import time

    from parkingtwin.service.ownership import HandoffPolicy, Ownership
    from parkingtwin.service.settled import Settled
    from parkingtwin.service.shards import ReplayBuffer
    from parkingtwin.tiles.state import FrameLog

    ingest, ledger, cache, committer, store = parts
    ds = IcparkDataset(tiny_ds)
    ranges, replay, now = _Ranges([]), ReplayBuffer(2**28), time.time()
    ranges.tiles = frozenset({(0, 0)})  # owns a range already: no takeover
    for i in range(6):  # frames 0-4 arrived a minute ago, frame 5 just now
        replay.add(now - 60 if i < 5 else now, KEYS.frames("r1"), "r1", i, frame_message(ds, i))
    holds = Settled()
    for i in (0, 1, 4):  # the peer was cut off from frames 2 and 3
        holds.add("r1", i)
    ranges.peers = {"wb": {1: holds}}
    own = Ownership(ranges, replay, store, ingest, Checkpoints(store, cache, committer, None, ledger, ingest),
                    committer, ledger, lambda r, tiles: None)
    sent = []
    own.hand_off = lambda peer, robot, data: sent.append((peer, robot, data))
    own.handoff = HandoffPolicy(after_s=5.0, again_s=10.0, per_round=16, every_s=0.0)
    assert own.offer(time.monotonic()) == 2 and [p for p, _, _ in sent] == ["wb", "wb"]
    assert [d for _, _, d in sent] == [replay.items[2][4], replay.items[3][4]]
    assert own.offer(time.monotonic()) == 0  # offered already, not yet again_s ago
    assert own.offer(time.monotonic() + 11.0) == 2  # still lacking: offered again
    holds.add("r1", 2), holds.add("r1", 3)
    assert own.offer(time.monotonic() + 30.0) == 0
    # the receiving side: an offer of a frame it fused already is known, not a duplicate reject
    assert ingest.handle(1.0, KEYS.frames("r1"), sent[0][2])
    assert not ingest.handle(1.0, KEYS.handoff("me", "r1"), sent[0][2])
    assert ledger.stats.handoffs["known"] == 1 and not ledger.stats.rejects
    assert not ingest.handle(1.0, KEYS.frames("r1"), sent[0][2], resend=True)  # a robot's resend: known too
    assert ledger.stats.resends["known"] == 1 and not ledger.stats.rejects
    assert not ingest.handle(1.0, KEYS.frames("r2"), sent[0][2], resend=True)  # on another robot's key: refused
    assert ledger.stats.resends["known"] == 1 and ledger.stats.rejects[Reason.ROBOT_MISMATCH] == 1
    ledger.stats.rejects.clear()
    assert ingest.handle(1.0, KEYS.handoff("me", "r1"), sent[1][2])  # one it lacked: fused
    assert ("r1", 3) in ingest.session_log
    ingest.session_log = FrameLog()  # as after a takeover: the tiles hold frame 3 (from the store), this run not
    assert not ingest.handle(1.0, KEYS.handoff("me", "r1"), sent[1][2])
    assert ledger.stats.handoffs["known"] == 2 and not ledger.stats.rejects


class _Sample:
    """What zenoh hands the frames callback: a key, a payload and no attachment (not a resend)."""

    def __init__(self, key: str, data: bytes):
        self.key_expr, self.payload, self.attachment = key, _Payload(data), None


class _Payload:
    def __init__(self, data: bytes):
        self.data = data

    def __len__(self) -> int:
        return len(self.data)

    def to_bytes(self) -> bytes:
        return self.data


def test_the_frames_callback_bounds_what_it_copies(parts):
    from parkingtwin.service.transport import Transport
    from parkingtwin.service.updates import TileUpdates

    _, ledger, _, _, store = parts
    inbox = FairInbox(2, 2**20, 1)
    t = Transport(None, KEYS, "w", inbox, Ledger(1), FrameLimits(10**6, 1000), TileUpdates(None, store, KEYS, "w"),
                  Trajectories(10, 0.1, 1))
    try:
        t.on_frame(_Sample(KEYS.frames("r1"), b"x" * 2000))  # over the limit: refused before it is copied
        for _ in range(3):
            t.on_frame(_Sample(KEYS.frames("r1"), b"x" * 10))  # the third finds r1's queue full
        t.on_frame(_Sample(KEYS.frames("r2"), b"x" * 10))  # one robot at most: r2 refused
        st = t.ledger.stats
        assert st.received == 5 and st.rejects[Reason.OVERSIZE] == 1 and inbox.qsize() == 2
        assert st.drops == {"queue_full": 1, "too_many_robots": 1} and t.ledger.robots["r1"]["dropped"] == 1
        assert "r2" not in t.ledger.robots  # no entry made for a robot past the bound
    finally:
        t.answers.close()


def test_a_bake_of_a_tile_the_worker_was_fenced_off_is_withheld(parts):
    """Once the store fenced a worker off a range (its newer owner serves the tiles), the bakes it still makes of
    them from what it fused before are not published to the dashboards: they are withheld, and counted."""
    from types import SimpleNamespace

    from parkingtwin.service.updates import TileUpdates

    store, puts = parts[4], []
    owned = {"0_0"}
    session = SimpleNamespace(put=lambda key, data, **kw: puts.append(key))
    updates = TileUpdates(session, store, KEYS, "w", owns=lambda key: key in owned)
    bake = SimpleNamespace(glb=b"glb", textures=None, base=0)
    updates.published((0, 0), 1, bake, 3)
    owned.clear()  # fenced off
    updates.published((0, 0), 2, bake, 4)
    assert puts == [KEYS.tile("0_0")] and updates.withheld == 1
    assert updates.manifest["0_0"]["baked"] == 1


def test_a_tile_another_writer_committed_meanwhile_is_loaded_again_with_the_kept_frames(parts, tiny_ds):
    """The window of a takeover: an owner fenced off a moment later still landed a commit after this worker had
    loaded the tile. This worker's next commit of the tile is refused (its base is stale) and not retried for ever:
    the tile is loaded again from the store (which holds the other writer's frame) and every kept frame is fused
    into it again; the refused commit's frames are not said held meanwhile, and the next commit holds them all."""
    from parkingtwin.service.ownership import Ownership
    from parkingtwin.service.shards import ReplayBuffer

    ingest, ledger, cache, committer, store = parts
    ds = IcparkDataset(tiny_ds)
    kept = [frame_message(ds, i) for i in range(2)]
    assert ingest.handle(1.0, KEYS.frames("r1"), kept[0])
    seen = sorted(set(ledger.pending))
    ranges, replay = _Ranges(seen), ReplayBuffer(2**28)
    ranges.tiles, ranges.owned = frozenset(seen), {1}  # owns the range already: no takeover
    baker = Baker(store, lambda *_: None, hooks=BakeHooks(live=lambda tile: cache.tiles.get(tile))).start()
    own = Ownership(ranges, replay, store, ingest, Checkpoints(store, cache, committer, baker, ledger, ingest),
                    committer, ledger, lambda r, tiles: None)
    committer.on_lost = own._lost
    ingest.on_handled, own.checkpoints.on_mark = own.durable.handled, own.durable.mark
    for i, data in enumerate(kept):
        replay.add(1.0, KEYS.frames("r1"), "r1", i, data)
    own.durable.handled("r1", 0)
    assert ingest.handle(1.0, KEYS.frames("r1"), kept[1])
    tile = seen[0]
    other = TileStore.open(store.path, "r+").load_state(tile)  # the other writer, from the version loaded here
    other.log.add("r9", 99)
    other.dirty = other.unsaved = True
    TileStore.open(store.path, "r+").commit_state(other)
    own.checkpoints.checkpoint(commit=True)
    assert committer.drain(30)
    assert committer.error is None and tile not in committer.fenced  # dropped, not retried
    own.round()
    assert own.reloads and own.reloads[0]["tiles"] == [f"{tile[0]}_{tile[1]}"]
    assert ("r1", 0) not in own.durable.settled.get(1, ())  # the dropped commit's frames: not held yet
    assert {("r9", 99), ("r1", 0), ("r1", 1)} <= {(r, s) for r, ss in cache.tiles[tile].log.frames.items()
                                                   for s in ss}
    own.checkpoints.checkpoint(commit=True)
    assert committer.drain(30)
    own.round()
    baker.close()
    assert store.load_state(tile).log.frames == {"r9": {99}, "r1": {0, 1}}
    assert ("r1", 0) in own.durable.settled[1] and ("r1", 1) in own.durable.settled[1]

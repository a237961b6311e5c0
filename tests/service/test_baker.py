"""The bake thread's share of the time: under overload it sheds bake rounds, not frames."""

import time
from dataclasses import replace
from types import SimpleNamespace

import pytest

from parkingtwin.service.baker import BakeHooks, Baker, BakeSchedule
from parkingtwin.service.latency import FrameTimes
from parkingtwin.service.stored_bakes import StoredBakes
from parkingtwin.tiles.incremental import LiveBake
from parkingtwin.tiles.state import BakeOffer, Changes

ROUND_S = 0.1


def _baker(publish, **kw) -> Baker:
    """A Baker on the stub store, ``kw`` split into its schedule and its hooks by name."""
    hooks = {k: kw.pop(k) for k in list(kw) if k in BakeHooks.__dataclass_fields__}
    return Baker(_Store(), publish, schedule=BakeSchedule(**kw), hooks=BakeHooks(**hooks))


def _offer(tile=(0, 0)) -> BakeOffer:
    """An offer of a tile with one frame, labelled 1 (its state not kept: the stub bakes none)."""
    return BakeOffer(tile, 1, 1, Changes())


OFFER = _offer()


class _Store:
    """What the baker reads of a store (every tile has fused frames and a baked GLB) and writes (its bakes)."""

    floor_n, ceiling_n = 8, 4
    geometry = SimpleNamespace(floor_texel_m=0.025, ceiling_texel_m=0.08, wall_texel_m=0.02)

    def state_info(self, tile):
        return {"frames": 1}

    def read_baked(self, tile):
        return 1, b"glb"

    def write_baked(self, tile, version, glb, fence=None):
        pass


@pytest.fixture
def rounds(monkeypatch):
    starts: list[float] = []

    def bake_round(self, tiles):
        starts.append(time.monotonic())
        time.sleep(ROUND_S)

    monkeypatch.setattr(Baker, "_bake", bake_round)
    return starts


def _keep_busy(b: Baker, seconds: float) -> None:
    """A tile offered every 10 ms for ``seconds``: always something to bake."""
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        b.offer({(0, 0): OFFER})
        time.sleep(0.01)


@pytest.mark.parametrize("share", [1.0, 0.25])
def test_rounds_take_at_most_their_share(rounds, share):
    b = _baker(lambda *a: None, share=share).start()
    _keep_busy(b, 1.6)
    b.close()
    gaps = [b - a for a, b in zip(rounds, rounds[1:], strict=False)]
    assert len(gaps) >= 2
    if share == 1.0:  # back to back
        assert max(gaps) < ROUND_S * 2 and b.shed.held_s < 0.1
    else:  # each round waits three of its own lengths: bakes take a quarter of the time
        assert min(gaps) > ROUND_S / share * 0.9 and b.shed.held_s > 0.5
        assert ROUND_S * len(rounds) / (rounds[-1] + ROUND_S - rounds[0]) < share * 1.3


def test_rounds_are_shed_only_under_load(rounds):
    """While the robots' queues are short, a round follows the last at once whatever the share; once a queue is
    more than a quarter full, rounds are held back to the share (and status says it sheds)."""
    load = {"fill": 0.0}
    b = _baker(lambda *a: None, share=0.25, load=lambda: load["fill"]).start()
    _keep_busy(b, 0.8)
    light = len(rounds)
    assert b.shed.held_s < 0.1 and not b.shed.shedding
    load["fill"] = 0.5
    _keep_busy(b, 1.2)
    heavy = len(rounds) - light
    b.close()
    assert light >= 6 and heavy <= 4 and b.shed.held_s > 0.5


def test_close_does_not_wait_for_the_share(rounds):
    b = _baker(lambda *a: None, share=0.01).start()  # a round then 9.9 s of hold
    b.offer({(0, 0): OFFER})
    assert b.wait(5)
    b.offer({(1, 0): OFFER})  # held back ...
    time.sleep(0.05)
    assert len(rounds) == 1
    t = time.monotonic()
    b.close()  # ... but baked at once on close
    assert len(rounds) == 2 and time.monotonic() - t < 1


def test_share_is_checked():
    with pytest.raises(ValueError, match="bake share"):
        _baker(lambda *a: None, share=0)


class _Live:
    """What the baker uses of LiveBakes: a bake that leaves the inference for later, and that inference."""

    def __init__(self):
        self.baked: list[tuple[tuple, bool]] = []
        self.inferred: list[tuple] = []
        self.infer_s = 0.05

    def bake(self, offer, infer=True):
        self.baked.append((offer.tile, infer))
        return LiveBake(b"glb")

    def infer(self, tile, relabel):
        time.sleep(self.infer_s)
        version = relabel(tile, 1)
        if version is None:
            return None
        self.inferred.append(tile)
        return version, 1, LiveBake(b"glb+inferred", {"part": b"png"}, 1)

    def reinfer(self, tile, parts):
        return any(t == tile for t, _ in self.baked)

    def forget(self, tile):
        pass


def test_the_inference_waits_until_the_frames_can_spare_the_time():
    """With ``relabel``, a round bakes without inference and publishes at once; the inference follows, one tile at a
    time, only while no tile waits and the queues are short, under the new label; ``wait`` includes it."""
    load = {"fill": 0.5}
    published, labels = [], {}
    b = _baker(lambda t, v, bake, frames: published.append((t, v, bake.glb)), load=lambda: load["fill"],
              relabel=lambda tile, v: labels.setdefault(tile, v + 1))
    b.live = _Live()
    b.start()
    now = time.time()
    b.expect((0, 0), 1, [FrameTimes(now, now, now)], now)
    b.offer({(0, 0): OFFER, (1, 0): _offer((1, 0))})
    time.sleep(0.4)
    assert b.live.baked == [((0, 0), False), ((1, 0), False)]  # baked without inference ...
    assert [p[2] for p in published] == [b"glb", b"glb"] and b.live.inferred == []  # ... and not inferred under load
    assert b.latency.summary()["n"] == 1
    load["fill"] = 0.0
    assert b.wait(5)
    assert sorted(b.live.inferred) == [(0, 0), (1, 0)] and not b.to_infer
    assert sorted((t, v) for t, v, glb in published if glb == b"glb+inferred") == [((0, 0), 2), ((1, 0), 2)]
    assert b.stored.latest[(0, 0)] == (2, b"glb+inferred") and b.latency.summary()["n"] == 1  # no frame waited for it
    b.close()


def test_an_inference_is_done_on_close_and_skipped_for_a_changed_tile():
    load = {"fill": 0.5}
    b = _baker(lambda *a: None, load=lambda: load["fill"], relabel=lambda tile, v: None if tile == (1, 0)
              else v + 1)
    b.live = _Live()
    b.start()
    b.offer({(0, 0): OFFER, (1, 0): _offer((1, 0))})
    time.sleep(0.3)
    assert b.live.inferred == []
    b.close()  # under load, but closing: the stored bakes carry the inference
    assert b.live.inferred == [(0, 0)] and b.stored.latest[(0, 0)][0] == 2 and b.stored.latest[(1, 0)][0] == 1


def test_a_tile_is_inferred_at_most_every_infer_every_s():
    b = _baker(lambda *a: None, load=lambda: 0.0, relabel=lambda tile, v: v + 1, infer_every_s=30)
    b.live = _Live()
    b.start()
    b.offer({(0, 0): OFFER})
    time.sleep(0.3)
    assert b.live.inferred == [(0, 0)]  # the first at once
    b.offer({(0, 0): OFFER})
    time.sleep(0.3)
    assert b.live.inferred == [(0, 0)] and (0, 0) in b.to_infer  # not again within 30 s ...
    assert b.wait(5) and b.live.inferred == [(0, 0), (0, 0)]  # ... unless someone waits for the bakes
    b.close()


def test_a_tile_whose_neighbours_walls_changed_far_from_the_border_is_inferred_again_not_baked():
    """What only the inference reads of a neighbour changed: the tile's last bake is inferred again when idle, no
    bake; a tile with no kept bake, or a baker that infers in every bake, says so (the worker bakes it instead)."""
    from parkingtwin.geometry import Surface

    b = _baker(lambda *a: None, load=lambda: 0.0, relabel=lambda tile, v: v + 1)
    b.live = _Live()
    b.start()
    b.offer({(0, 0): OFFER})
    assert b.wait(5) and b.live.inferred == [(0, 0)]
    assert b.reinfer((0, 0), {Surface.WALL}) and not b.reinfer((5, 5), {Surface.WALL})
    assert b.wait(5) and b.live.inferred == [(0, 0), (0, 0)] and b.live.baked == [((0, 0), False)]
    b.close()
    at_once = _baker(lambda *a: None, load=lambda: 0.0)
    at_once.live = _Live()
    assert not at_once.reinfer((0, 0), {Surface.WALL})


def _until(cond, timeout_s: float = 10.0) -> float:
    """Poll ``cond`` until true; the monotonic time it became so (AssertionError after ``timeout_s``)."""
    end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.01)
    return time.monotonic()


def test_a_tile_only_its_neighbours_frames_changed_waits_behind_the_frames_tiles(monkeypatch):
    """The frames' tiles first: a tile offered with no frame of its own (the seams a neighbour's frame moved) joins a
    round only once no frame waits, or after ``neighbour_wait_s``; closing takes it at once."""
    baked: list[list] = []
    monkeypatch.setattr(Baker, "_bake", lambda self, tiles: baked.append(list(tiles)))
    waiting = {"frames": True}
    b = _baker(lambda *a: None, frames_waiting=lambda: waiting["frames"], neighbour_wait_s=2.0)
    framed, seams = (0, 0), (1, 0)
    now = time.time()
    b.expect(framed, 1, [FrameTimes(now, now, now)], now)
    b.expect(seams, 1, [], now)
    b.offer({framed: _offer(framed), seams: _offer(seams)})
    assert not b.ready()  # a frame's tile is queued
    t0 = time.monotonic()
    b.start()
    _until(lambda: len(baked) == 1)
    assert baked == [[framed]] and b.ready()  # the seams wait, and do not hold the next checkpoint back
    assert _until(lambda: len(baked) == 2) - t0 >= 2.0 and baked[1] == [seams]  # ... at most neighbour_wait_s
    b.expect(seams, 2, [], now)
    b.offer({seams: _offer(seams)})
    time.sleep(0.3)
    assert len(baked) == 2
    waiting["frames"] = False  # no frame waits: the seams follow at once
    _until(lambda: len(baked) == 3, 1.5)
    assert baked[-1] == [seams]
    b.close()


def test_the_inference_waits_while_frames_wait_at_most_infer_starve_s(monkeypatch):
    inferred: list = []
    monkeypatch.setattr(Baker, "_infer", lambda self, tile: inferred.append((tile, time.monotonic())))
    waiting = {"frames": True}
    b = _baker(lambda *a: None, frames_waiting=lambda: waiting["frames"], infer_starve_s=2.0,
              load=lambda: 0.0)  # (the robots' queues short: an inference is not shed for load)
    t0 = time.monotonic()
    with b.cv:
        b.to_infer[(0, 0)] = t0
        b.to_infer[(1, 0)] = t0 + 60  # (queued later: not starved within the test)
    b.start()
    time.sleep(0.5)
    assert inferred == []  # frames wait for rounds: no inference
    _until(lambda: len(inferred) == 1)
    assert inferred[0][0] == (0, 0) and inferred[0][1] - t0 >= 2.0  # starved: inferred anyway
    waiting["frames"] = False
    _until(lambda: len(inferred) == 2, 1.5)  # idle: the rest at once
    assert inferred[1][0] == (1, 0)
    b.close()


def test_a_fenced_workers_bakes_stay_out_of_the_store():
    """A sharded worker stores bakes under its tiles' fences: none of a tile it owns no more, and none the store
    refuses (a newer owner took the range before this worker learnt it): that one is reported, as a commit is."""
    from parkingtwin.tiles.store import Fenced

    written, fenced = [], []

    def write_baked(tile, version, glb, fence):
        if fence == ("1of2", 1):
            raise Fenced("1_0", "range 1of2 was taken over", "")
        written.append((tile, version, fence))

    store = _Store()
    store.write_baked = write_baked
    b = StoredBakes(store)
    b.fence_of = {(0, 0): ("0of2", 3), (1, 0): ("1of2", 1)}.get  # (2, 0): a range given up already
    b.on_fenced = lambda tile, exc: fenced.append(tile)
    for tile, version in (((0, 0), 3), ((1, 0), 4), ((2, 0), 5)):
        b.put(tile, version, b"glb")
    b.write(everything=True)
    assert written == [((0, 0), 3, ("0of2", 3))] and fenced == [(1, 0)] and not b.unwritten


def test_the_oldest_frame_waiting_is_said_while_the_bake_has_work():
    """What the fuse thread waits on: the oldest frame handed over and not shown, while the thread has work (a frame
    of a bake that failed, left with no round to come, holds nothing up)."""
    b = _baker(lambda *a: None)
    b.expect((0, 0), 1, [FrameTimes(99.0, 99.5, 100.0), FrameTimes(100.0, 100.5, 101.0)], 102.0)
    assert b.oldest_waiting() is None  # nothing to bake
    b.offer({(0, 0): OFFER})
    assert b.oldest_waiting() == 100.0
    b.expect((1, 0), 1, [], 102.0)  # a tile baked for its neighbours' frames only
    b.offer({(1, 0): _offer((1, 0))})
    assert b.oldest_waiting() == 100.0
    b.start().close()  # (the stub store cannot bake: the round fails)
    assert b.awaiting.framed((0, 0)) and b.oldest_waiting() is None


def test_a_round_waiting_does_not_wait_for_the_last_rounds_store_writes():
    """The bakes are stored by a thread of their own: a tile offered while one bakes is baked and published while
    the first one's slow write runs, and a tile's writes are at most every ``write_every_s``; ``wait`` stores all."""
    events: list[tuple[str, tuple]] = []

    def write_baked(tile, version, glb, fence):
        events.append(("write", tile, version))
        time.sleep(0.5)  # a slow store
        events.append(("written", tile, version))

    store = _Store()
    store.write_baked = write_baked
    b = Baker(store, lambda t, v, bake, frames: events.append(("publish", t, v)),
              schedule=BakeSchedule(write_every_s=30))
    live = b.live = _Live()
    bake = live.bake

    def bake_and_offer(offer, infer=True):  # a frame of another tile fused while this one bakes
        if offer.tile == (0, 0):
            time.sleep(0.05)
            b.offer({(1, 0): _offer((1, 0))})
        return bake(offer, infer)

    live.bake = bake_and_offer
    b.start()
    b.offer({(0, 0): OFFER})
    time.sleep(0.2)
    b.offer({(0, 0): replace(OFFER, version=2)})  # baked again within 30 s of its first write ...
    end = time.monotonic() + 10
    while ("written", (1, 0), 1) not in events and time.monotonic() < end:
        time.sleep(0.05)
    writes = [e for e in events if e[0] == "write"]
    assert writes == [("write", (0, 0), 1), ("write", (1, 0), 1)]  # ... and not stored again yet
    order = [e[:2] for e in events]
    assert order.index(("publish", (1, 0))) < order.index(("written", (0, 0)))  # not behind (0, 0)'s write
    assert ("publish", (0, 0), 2) in events
    assert b.wait(5) and events[-2:] == [("write", (0, 0), 2), ("written", (0, 0), 2)] and not b.stored.unwritten
    b.close()

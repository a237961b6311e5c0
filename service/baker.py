"""The worker's bake thread: fused tiles in, tile GLBs out, and how long each frame took to show.

The fuse thread offers it the tiles fused since its last checkpoint (:meth:`Baker.offer`); it bakes them in rounds
that take every tile offered meanwhile, reading the fuse thread's states in memory and baking only what changed
(tiles/incremental.py), and hands each bake to ``publish`` as soon as it is baked: the whole GLB and, where the
tile's last bake was kept, the images of the parts that changed (the worker sends those alone, a texture-only
update), and to :class:`StoredBakes` (service/stored_bakes.py), which answers late joiners and stores them (``baked/``)
in a thread of its own, at most every ``write_every_s`` per tile. Under overload it sheds bakes before the worker
drops frames: while a robot's queue is more than ``SHED_AT`` full, after a round of d seconds it waits
d (1 - share) / share before the next (``[service] bake_share``), so that baking takes at most that share of the time
and fusion the rest; below it, a round starts as soon as tiles are offered. The fuse thread says which frames each
offered version holds (:meth:`Baker.expect`), so the latency from a frame's arrival to the publication of a tile
holding it is measured, stage by stage (service/latency.py).

Given ``relabel`` (:meth:`parkingtwin.tiles.cache.TileCache.relabel`), the inference of never-seen texels, most of a
bake's time, leaves the frames' path: a round bakes what the frames saw and publishes it, and while no tile waits
and no robot's queue is filling (or when closing, or someone waits for the bakes), the thread infers the rest of
each tile baked so, one tile at a time, and publishes that under a new label (:meth:`LiveBakes.infer`).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace

from parkingtwin.fusion import ColourMode
from parkingtwin.geometry import Surface
from parkingtwin.params import ServiceParams
from parkingtwin.threads import lower_priority
from parkingtwin.tiles.grid import TileId
from parkingtwin.tiles.incremental import LiveBake, LiveBakes
from parkingtwin.tiles.state import BakeOffer, TileState
from parkingtwin.tiles.store import TileStore

from .latency import Awaiting, FrameTimes
from .stored_bakes import StoredBakes

__all__ = ["BakeHooks", "BakeSchedule", "Baker", "Shedding"]


SHED_AT = 0.25  # the fill of a robot's queue above which bakes are shed


@dataclass(frozen=True)
class BakeSchedule:
    """When the bake thread bakes. ``share``: of the machine's time, at most, under load (the rest sheds bakes);
    ``texture``: the updates' codec; ``infer``: unseen parts inferred when idle (False: at once, every bake), each
    tile at most every ``infer_every_s``, starved of it at most ``infer_starve_s`` by waiting frames; a tile offered
    only for its neighbours' frames waits at most ``neighbour_wait_s``; bakes are stored every ``write_every_s``;
    a round is not held back for the share once a frame has waited half of ``max_lag_s`` (0: always may be); the
    last bakes are kept up to ``kept_mb`` (:class:`LiveBakes`)."""

    share: float = 1.0
    texture: str = "png"
    infer: bool = True
    infer_every_s: float = 0.0
    infer_starve_s: float = 10.0
    neighbour_wait_s: float = 1.0
    write_every_s: float = 0.0
    max_lag_s: float = 0.0
    kept_mb: float = 512.0

    @classmethod
    def of(cls, sp: ServiceParams) -> BakeSchedule:
        """A worker's schedule, from its ``[service]`` parameters (bakes stored as often as the states)."""
        return cls(sp.bake_share, sp.texture, sp.infer_unseen, sp.infer_every_s, sp.infer_starve_s,
                   sp.neighbour_wait_s, sp.commit_every_s, sp.bake_lag_s, sp.bakes_kept_mb)


@dataclass(frozen=True)
class BakeHooks:
    """What the bake thread asks of the worker. ``on_error(text)``: a bake that failed; ``load()``: the inbox's
    fill in [0, 1] (None: always shed by the share); ``live(tile)``: the fuse thread's state of a tile (read under
    its lock; None: the store's); ``relabel(tile, version)``: a new label for an inference on an unchanged state;
    ``frames_waiting()``: frames fused or queued that no round took yet; ``newest(tile)``: the newest state of a
    tile whose offer's state was evicted (None: the store's)."""

    on_error: Callable[[str], None] | None = None
    load: Callable[[], float] | None = None
    live: Callable[[TileId], TileState | None] | None = None
    relabel: Callable[[TileId, int], int | None] | None = None
    frames_waiting: Callable[[], bool] | None = None
    newest: Callable[[TileId], TileState] | None = None


class Shedding:
    """When a round may start under overload: while a robot's queue is more than ``SHED_AT`` full (``load()``, the
    inbox's fill; None: always), a round of d s is followed by d (1 - share) / share without one, unless a frame has
    waited half of ``max_lag_s`` (the fuse thread waits for the bake at the whole: holding the round longer would
    stall both). ``held_s``: the rounds' time held back; ``shedding``: whether the last round was. Not locked: the
    bake thread's lock guards it."""

    def __init__(self, share: float, load: Callable[[], float] | None, max_lag_s: float = 0.0) -> None:
        if not 0 < share <= 1:
            raise ValueError(f"bake share {share} is not in (0, 1]")
        self.share, self.load, self.max_lag_s = share, load or (lambda: 1.0), max_lag_s
        self.shedding, self.held_s = False, 0.0
        self.next = 0.0  # monotonic time before which no round starts under overload

    def overloaded(self) -> bool:
        return self.load() > SHED_AT

    def holds(self, oldest: Callable[[], float | None]) -> bool:
        """Whether a round is held back now; ``oldest()``: when the oldest frame waiting for it was fused (epoch s;
        None: none), asked only with ``max_lag_s``."""
        if time.monotonic() >= self.next or not self.overloaded():
            return False
        if not self.max_lag_s:
            return True
        fused = oldest()
        return fused is None or time.time() - fused < self.max_lag_s / 2

    def after(self, round_s: float, extra_s: float = 0.0) -> None:
        """A round took ``round_s``: the next may start that share of the time later, and ``extra_s`` after."""
        self.next = time.monotonic() + round_s * (1 - self.share) / self.share + extra_s


class Baker:
    """The bake thread of ``store``: offered tiles baked as ``schedule`` says, each published with ``publish(tile,
    version, bake, frames)``."""

    def __init__(self, store: TileStore, publish: Callable[[TileId, int, LiveBake, int], None],
                 mode: ColourMode = ColourMode.C, schedule: BakeSchedule = BakeSchedule(),
                 hooks: BakeHooks = BakeHooks()) -> None:
        h = hooks
        self.store, self.publish, self.on_error = store, publish, h.on_error
        self.shed = Shedding(schedule.share, h.load, schedule.max_lag_s)
        self.offers: dict[TileId, BakeOffer] = {}  # the newest offer of each tile to bake
        self.stored = StoredBakes(store, schedule.write_every_s)  # the newest bake of each tile, and in the store
        self.stored.on_error = h.on_error
        self.live = LiveBakes(store, mode, schedule.texture, live=h.live, infer=schedule.infer, load=h.newest,
                              keep_mb=schedule.kept_mb)
        self.relabel = h.relabel if schedule.infer else None  # None: a bake infers at once
        # tiles whose last bake left the inference for later, oldest first: since when (monotonic s)
        self.to_infer: dict[TileId, float] = {}
        self.flushing = 0  # callers of wait(): the inference is done whatever the load
        self.infer_every_s = schedule.infer_every_s
        # frames fused or queued that no round has taken yet: the inference waits for them (at most infer_starve_s)
        self.frames_waiting = h.frames_waiting or (lambda: False)
        self.infer_starve_s = schedule.infer_starve_s
        # a tile offered only for its neighbours' frames waits behind the frames' tiles, at most this long
        self.neighbour_wait_s = schedule.neighbour_wait_s
        self.seams_since: dict[TileId, float] = {}  # ... since when (monotonic s)
        self.inferred_at: dict[TileId, float] = {}  # when each tile was last inferred (monotonic s)
        self.cv = threading.Condition()
        self.to_bake: set[TileId] = set()
        # per tile, not yet shown: (version, the frames in it, handed to the bake)
        self.awaiting = Awaiting()
        self.latency = self.awaiting.book
        self.busy = self.done = False
        self.bakes, self.bake_s, self.published, self.infer_s = 0, 0.0, 0, 0.0
        self.error: OSError | None = None  # the store could not be written at the last bake
        self.retry_s = 0.0  # the wait before baking again after such a failure (doubles to 30 s)
        self.thread = threading.Thread(target=self._run, name="bake", daemon=True)

    def start(self) -> Baker:
        self.stored.start()
        self.thread.start()
        return self

    def expect(self, tile: TileId, version: int, frames: list[FrameTimes], handed: float) -> None:
        """``frames`` are in the tile's ``version``, handed to the bake at ``handed`` (epoch s; fuse thread)."""
        with self.cv:
            self.awaiting.add(tile, version, frames, handed)

    def offer(self, offers: dict[TileId, BakeOffer]) -> None:
        """Bake these tiles in the next round, each from its offer (what it changed joined with what an offer not
        baked yet changed). One round sees them all (a seam halo reads the neighbours' newest)."""
        with self.cv:
            for tile, offer in offers.items():
                self.to_bake.add(tile)
                was = self.offers.get(tile)
                if was is not None:
                    both = None if was.changed is None or offer.changed is None else was.changed | offer.changed
                    offer = replace(offer, changed=both)
                self.offers[tile] = offer
            self.cv.notify_all()

    def forget(self, tile: TileId) -> None:
        """Drop a tile from the queue and its expected frames (a reset tile stays a tombstone)."""
        with self.cv:
            self.to_bake.discard(tile)
            self.seams_since.pop(tile, None)
            self.awaiting.drop(tile)
            self.offers.pop(tile, None)
            self.to_infer.pop(tile, None)
            self.inferred_at.pop(tile, None)
        self.stored.forget(tile)
        self.live.forget(tile)

    def _bake(self, tiles: list[TileId]) -> None:
        t0 = time.perf_counter()
        with self.cv:
            offers = [self.offers.pop(t) for t in tiles if t in self.offers]
        for offer in offers:  # each tile published as soon as it is baked
            if not offer.frames:  # an emptied tile is not baked
                continue
            t, v = offer.tile, offer.version
            bake = self.live.bake(offer, infer=self.relabel is None)
            baked = time.time()
            self.stored.put(t, v, bake.glb)
            if self.relabel is not None:
                with self.cv:
                    self.to_infer[t] = self.to_infer.pop(t, time.monotonic())
            self.publish(t, v, bake, offer.frames)
            self._shown(t, v, baked, time.time())
        with self.cv:
            self.bakes += 1
            self.bake_s += time.perf_counter() - t0

    def reinfer(self, tile: TileId, parts: set[Surface]) -> bool:
        """Infer ``parts`` of the tile's last bake again when idle (:meth:`LiveBakes.reinfer`); False when the
        inference is not left for later (``relabel`` None) or no bake of the tile is kept: then bake it instead."""
        if self.relabel is None or not self.live.reinfer(tile, parts):
            return False
        with self.cv:
            self.to_infer.setdefault(tile, time.monotonic())
            self.cv.notify_all()
        return True

    def _infer(self, tile: TileId) -> None:
        """Infer what the tile's last bake left for later and publish it (no frame waits for it: no latency)."""
        t0 = time.perf_counter()
        got = self.live.infer(tile, self.relabel)
        if got is not None:
            version, frames, bake = got
            self.stored.put(tile, version, bake.glb)
            self.publish(tile, version, bake, frames)
        with self.cv:
            self.infer_s += time.perf_counter() - t0

    def _shown(self, tile: TileId, version: int, baked: float, published: float) -> None:
        """The frames of ``tile`` up to ``version`` are on show: their latencies go to the book."""
        with self.cv:
            shown = self.awaiting.shown(tile, version)
            self.published += 1
        for frames, handed in shown:
            self.latency.add(frames, handed, baked, published)

    def oldest_waiting(self) -> float | None:
        """While the thread bakes or has tiles to bake: when the oldest frame handed to it and not yet shown was fused
        (epoch s; inf: none). None while it has nothing to do (waiting for it would not show a frame whose bake
        failed)."""
        with self.cv:
            if not (self.busy or self.to_bake):
                return None
            oldest = self.awaiting.oldest()
            return math.inf if oldest is None else oldest

    def ready(self) -> bool:
        """Whether a round could start now: no frame's tile queued, nothing baking (an inference, one tile's, ends
        first), and (under overload) the share allows it. (Handing tiles over while a round bakes was tried: rounds
        grew, p50 3.8 s against 1.9 s, RSS 1.9 GB.)"""
        with self.cv:
            return not self.busy and not any(self.awaiting.framed(t) for t in self.to_bake) and \
                not self.shed.holds(self.awaiting.oldest)

    def _inferable(self) -> TileId | None:
        """The tile to infer next (the longest waiting of those not inferred in the last ``infer_every_s``), when
        nothing waits to be baked, the frames can spare the time and none waits for a round (or the tile has waited
        ``infer_starve_s``); closing or waited for, every tile at once (under the lock)."""
        if not self.to_infer or self.to_bake:
            return None
        now, anyway = time.monotonic(), self.done or self.flushing
        if self.shed.overloaded() and not anyway:
            return None
        starve = None if anyway or not self.frames_waiting() else now - self.infer_starve_s
        due = (t for t, since in self.to_infer.items() if anyway or (
            now - self.inferred_at.get(t, -1e9) >= self.infer_every_s and (starve is None or since <= starve)))
        tile = next(due, None)
        if tile is not None:
            del self.to_infer[tile]
            self.inferred_at[tile] = now
        return tile

    def _round(self) -> set[TileId]:
        """The tiles the next round may take now (under the lock): those a frame waits for; a tile offered only for
        its neighbours' frames once none such waits and the fuse thread holds none, or once it has waited
        ``neighbour_wait_s``; every tile when closing or waited for."""
        if self.done or self.flushing:
            return set(self.to_bake)
        now = time.monotonic()
        framed = {t for t in self.to_bake if self.awaiting.framed(t)}
        if not framed and not self.frames_waiting():
            return set(self.to_bake)
        return framed | {t for t in self.to_bake - framed
                         if now - self.seams_since.setdefault(t, now) >= self.neighbour_wait_s}

    def _take(self) -> tuple[list[TileId], bool] | None:
        """The next round's tiles, once the share allows a round, and whether it is an inference left for later
        (one tile's); None: closed and nothing left."""
        with self.cv:
            while not (take := self._round()):
                tile = self._inferable()
                if tile is not None:
                    self.busy = True
                    return [tile], True
                if self.done and not self.to_infer and not self.to_bake:
                    return None
                self.cv.wait(0.05 if self.to_infer or self.to_bake else 0.5)
            t0 = time.monotonic()
            self.shed.shedding = False
            while not self.done and self.shed.holds(self.awaiting.oldest):
                self.shed.shedding = True
                self.cv.wait(max(min(0.05, self.shed.next - time.monotonic()), 0.001))
            self.shed.held_s += time.monotonic() - t0
            take = self._round() | take  # (what was offered while the share held the round back)
            self.to_bake -= take
            for t in take:
                self.seams_since.pop(t, None)
            self.busy = True
            return sorted(take), False

    def _run(self) -> None:
        # the frames first (parkingtwin.threads), by a little: at nice 10 the bake beside two CPU-bound processes got
        # a tenth of a core (two robots at 10 frames/s: p95 45 s, at nice 3 27 s; one robot alone 1.20 s)
        lower_priority(3)
        while True:
            job = self._take()
            if job is None:
                return
            tiles, later = job
            t0 = time.monotonic()
            try:
                if later:
                    self._infer(tiles[0])
                else:
                    self._bake(tiles)
                self.error = None
            except OSError as exc:  # the store cannot be written: bake these tiles again once it can (with backoff)
                with self.cv:
                    self.error = exc
                    if not self.done and not later:  # closing: the tiles stay dirty in the store for the next
                        self.to_bake |= set(tiles)  # worker's bake (an inference published is stored later)
                    self.retry_s = min(2 * self.retry_s, 30.0) if self.retry_s else 0.5
            except Exception as exc:  # count it and keep serving; the tiles stay dirty in the store for a later bake
                if self.on_error is not None:
                    self.on_error(f"bake {tiles}: {exc.__class__.__name__}: {exc}")
            finally:
                with self.cv:
                    self.busy = False
                    now = time.monotonic()
                    if not later:  # (an inference runs only when nothing is shed)
                        self.shed.after(now - t0, self.retry_s if self.error else 0.0)
                    if self.error is None:
                        self.retry_s = 0.0
                    self.cv.notify_all()

    def wait(self, timeout_s: float = 60.0) -> bool:
        """Block until every tile handed over has been baked, its inference too, published and stored."""
        with self.cv:
            self.flushing += 1
            self.cv.notify_all()
            try:
                done = self.cv.wait_for(lambda: not self.to_bake and not self.busy and not self.to_infer, timeout_s)
            finally:
                self.flushing -= 1
        self.stored.flush()
        return done

    def close(self) -> None:
        """Bake what is queued, then stop the thread."""
        with self.cv:
            self.done = True
            self.cv.notify_all()
        if self.thread.is_alive():
            self.thread.join()
        self.stored.close()

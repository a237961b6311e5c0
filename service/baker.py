"""The worker's bake thread: committed tiles in, tile GLBs out, and how long each frame took to show.

The committer tells it which tiles it has written (:meth:`Baker.committed`); it bakes them from their committed states
(it is the only writer of the store's ``baked/``), in rounds that take every tile committed meanwhile, and hands each
GLB to ``publish``; it bakes from the snapshots the committer just wrote (handed over with the commit), not from the
store. Under overload it sheds bakes before the worker drops frames: while a robot's queue is more than ``SHED_AT``
full, after a round of d seconds it waits d (1 - share) / share before the next (``[service] bake_share``), so that
baking takes at most that share of the time and fusion the rest; below it, a round starts as soon as tiles are committed
(a frame's colours show within a bake of its checkpoint). The fuse thread says which frames each checkpointed version
holds (:meth:`Baker.expect`), so the latency from a frame's arrival to the publication of a tile holding it is measured.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable

from parkingtwin.tiles.build import bake_store
from parkingtwin.tiles.grid import TileId
from parkingtwin.tiles.state import TileState
from parkingtwin.tiles.store import TileStore

__all__ = ["Baker"]


SHED_AT = 0.25  # the fill of a robot's queue above which bakes are shed


class Baker:
    def __init__(self, store: TileStore, publish: Callable[[TileId, int, bytes], None], mode: str = "C",
                 on_error: Callable[[str], None] | None = None, share: float = 1.0,
                 load: Callable[[], float] | None = None, texture: str = "png") -> None:
        if not 0 < share <= 1:
            raise ValueError(f"bake share {share} is not in (0, 1]")
        self.store, self.publish, self.mode, self.on_error, self.share = store, publish, mode, on_error, share
        self.texture = texture
        self.load = load or (lambda: 1.0)  # without a measure of load, always shed by the share
        self.states: dict[TileId, TileState] = {}  # the newest committed snapshot of each tile to bake
        self.shedding = False  # whether the last round was held back for the share
        self.cv = threading.Condition()
        self.to_bake: set[TileId] = set()
        self.expected: dict[TileId, list[tuple[int, list[float]]]] = {}  # (version, arrival times) not yet shown
        self.latency: deque[float] = deque(maxlen=4096)  # seconds from a frame's arrival to its tile's update
        self.busy = self.done = False
        self.bakes, self.bake_s, self.published = 0, 0.0, 0
        self.held_s = 0.0  # time tiles waited for a bake because of the share (the bakes shed)
        self._next = 0.0  # monotonic time before which no round starts
        self.error: OSError | None = None  # the store could not be written at the last bake
        self.retry_s = 0.0  # the wait before baking again after such a failure (doubles to 30 s)
        self.thread = threading.Thread(target=self._run, name="bake", daemon=True)

    def start(self) -> Baker:
        self.thread.start()
        return self

    def expect(self, tile: TileId, version: int, arrivals: list[float]) -> None:
        """Frames that arrived at ``arrivals`` (epoch seconds) are in the tile's ``version`` (fuse thread)."""
        with self.cv:
            self.expected.setdefault(tile, []).append((version, arrivals))

    def committed(self, tile: TileId, version: int, state: TileState | None = None) -> None:
        """The committer's callback: ``tile`` is written at ``version``; ``state`` is what was written."""
        with self.cv:
            self.to_bake.add(tile)
            if state is not None:
                self.states[tile] = state
            self.cv.notify_all()

    def forget(self, tile: TileId) -> None:
        """Drop a tile from the queue and its expected frames (a reset tile stays a tombstone)."""
        with self.cv:
            self.to_bake.discard(tile)
            self.expected.pop(tile, None)
            self.states.pop(tile, None)

    def _bake(self, tiles: list[TileId]) -> None:
        t0 = time.perf_counter()
        with self.cv:
            states = {t: self.states.pop(t) for t in tiles if t in self.states}
        # an emptied tile is not baked
        tiles = [t for t in tiles if (states[t].frames if t in states else self.store.state_info(t).get("frames", 0))]
        bake_store(self.store, tiles, mode=self.mode, states=states, texture=self.texture)
        for t in tiles:
            got = self.store.read_baked(t)
            if got is None:
                continue
            self.publish(t, got[0], got[1])
            now = time.time()
            with self.cv:
                shown = [times for v, times in self.expected.get(t, []) if v <= got[0]]
                self.expected[t] = [(v, times) for v, times in self.expected.get(t, []) if v > got[0]]
                self.latency.extend(now - r for times in shown for r in times)
                self.published += 1
        with self.cv:
            self.bakes += 1
            self.bake_s += time.perf_counter() - t0

    def ready(self) -> bool:
        """Whether a round could start now: nothing queued or baking, and (under overload) the share allows it.
        (Handing tiles over while a round bakes was tried: rounds grew, p50 3.8 s against 1.9 s, RSS 1.9 GB.)"""
        with self.cv:
            return not self.busy and not self.to_bake and (time.monotonic() >= self._next or not self._overloaded())

    def _overloaded(self) -> bool:
        return self.load() > SHED_AT

    def _take(self) -> list[TileId] | None:
        """The next round's tiles, once the share allows a round (None: closed and nothing left)."""
        with self.cv:
            while not self.to_bake and not self.done:
                self.cv.wait(0.5)
            if not self.to_bake and self.done:
                return None
            t0 = time.monotonic()
            self.shedding = False
            while not self.done and time.monotonic() < self._next and self._overloaded():
                self.shedding = True
                self.cv.wait(min(0.05, self._next - time.monotonic()))
            self.held_s += time.monotonic() - t0
            tiles, self.to_bake = sorted(self.to_bake), set()
            self.busy = True
            return tiles

    def _run(self) -> None:
        while True:
            tiles = self._take()
            if tiles is None:
                return
            t0 = time.monotonic()
            try:
                self._bake(tiles)
                self.error = None
            except OSError as exc:  # the store cannot be written: bake these tiles again once it can (with backoff)
                with self.cv:
                    self.error = exc
                    if not self.done:  # closing: the tiles stay dirty in the store for the next worker's bake
                        self.to_bake |= set(tiles)
                    self.retry_s = min(2 * self.retry_s, 30.0) if self.retry_s else 0.5
            except Exception as exc:  # count it and keep serving; the tiles stay dirty in the store for a later bake
                if self.on_error is not None:
                    self.on_error(f"bake {tiles}: {exc.__class__.__name__}: {exc}")
            finally:
                with self.cv:
                    self.busy = False
                    now = time.monotonic()
                    self._next = now + (now - t0) * (1 - self.share) / self.share + (self.retry_s if self.error else 0)
                    if self.error is None:
                        self.retry_s = 0.0
                    self.cv.notify_all()

    def wait(self, timeout_s: float = 60.0) -> bool:
        """Block until every tile handed over has been baked and published."""
        with self.cv:
            return self.cv.wait_for(lambda: not self.to_bake and not self.busy, timeout_s)

    def close(self) -> None:
        """Bake what is queued, then stop the thread."""
        with self.cv:
            self.done = True
            self.cv.notify_all()
        if self.thread.is_alive():
            self.thread.join()

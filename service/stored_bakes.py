"""The live bakes' copy in the store (``baked/``), written by a thread of its own.

The bake thread publishes each bake and hands it here (:meth:`StoredBakes.put`); the newest of each tile answers a
late joiner (:attr:`StoredBakes.latest`) and is written to the store at most every ``every_s`` per tile, by the
``bake-store`` thread: no round waits for the disk (written by the bake thread, the writes took 23 % of its time in
the demo, and the next round waited for them). Exports and a restarted worker read the stored bakes; a worker killed
loses at most ``every_s`` of them, which its tiles' committed states bake again.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from parkingtwin.tiles.grid import TileId
from parkingtwin.tiles.store import Fenced, TileStore

__all__ = ["StoredBakes"]


def _store_bake(store: TileStore, tile: TileId, version: int, glb: bytes, fence: tuple[str, int] | None,
                on_fenced: Callable[[TileId, Fenced], None]) -> bool:
    """Store a bake under ``fence``; False (and ``on_fenced``) where a newer owner has the tile: its bakes are the new
    owner's to store."""
    try:
        store.write_baked(tile, version, glb, fence)
    except Fenced as exc:
        on_fenced(tile, exc)
        return False
    return True


class StoredBakes:
    """The newest bake of each tile (:attr:`latest`: version, GLB) and its copy in ``store``, each tile's written at
    most every ``every_s`` by :meth:`start`'s thread. A sharded worker's bakes are fenced as its commits are
    (``fence_of``: a tile's fence, None for one it no longer owns; ``on_fenced``: a tile a newer owner took).
    ``error``: the store's fault at the last write (retried with backoff, up to 30 s); ``on_error``: any other fault,
    counted."""

    def __init__(self, store: TileStore, every_s: float = 0.0) -> None:
        self.store, self.every_s = store, every_s
        self.latest: dict[TileId, tuple[int, bytes]] = {}
        self.unwritten: set[TileId] = set()  # tiles whose newest bake is not in the store yet
        self.written: dict[TileId, tuple[int, float]] = {}  # each tile's bake in the store: version, when (monotonic)
        self.fence_of: Callable[[TileId], tuple[str, int] | None] | None = None
        self.on_fenced: Callable[[TileId, Fenced], None] = lambda tile, exc: None
        self.on_error: Callable[[str], None] | None = None
        self.error: OSError | None = None
        self.cv = threading.Condition()
        self.write_lock = threading.Lock()
        self.done = False
        self.thread = threading.Thread(target=self._run, name="bake-store", daemon=True)

    def start(self) -> StoredBakes:
        self.thread.start()
        return self

    def put(self, tile: TileId, version: int, glb: bytes) -> None:
        """The tile's newest bake, published: stored once its tile's last write is ``every_s`` old."""
        with self.cv:
            self.latest[tile] = (version, glb)
            self.unwritten.add(tile)
            self.cv.notify_all()

    def forget(self, tile: TileId) -> None:
        with self.cv:
            self.latest.pop(tile, None)
            self.unwritten.discard(tile)
            self.written.pop(tile, None)

    def nbytes(self) -> int:
        with self.cv:
            return sum(len(glb) for _, glb in self.latest.values())

    def write(self, everything: bool = False) -> None:
        """Store the newest bakes of the tiles whose stored one is older than ``every_s`` (all with ``everything``).
        Raises the store's OSError (those tiles stay unwritten) or any other fault."""
        now = time.monotonic()
        with self.cv:
            due = {t for t in self.unwritten if everything or now - self.written.get(t, (0, -1e9))[1] >= self.every_s}
            self.unwritten -= due
            todo = {t: self.latest[t] for t in due}
        with self.write_lock:
            for t, (v, glb) in sorted(todo.items()):
                fence = self.fence_of(t) if self.fence_of is not None else None
                if v <= self.written.get(t, (0, 0.0))[0] or (fence is None and self.fence_of is not None):
                    continue
                try:
                    if not _store_bake(self.store, t, v, glb, fence, self.on_fenced):
                        continue
                except OSError:
                    with self.cv:
                        self.unwritten.add(t)  # written later (the store's fault is said in status)
                    raise
                with self.cv:
                    self.written[t] = (v, now)

    def _next_s(self) -> float:
        """Seconds until the next bake is due (under the lock; 0.5 when none waits: woken by :meth:`put`)."""
        now = time.monotonic()
        waits = [self.written.get(t, (0, -1e9))[1] + self.every_s - now for t in self.unwritten]
        return max(0.0, min(waits)) if waits else 0.5

    def _run(self) -> None:
        retry_s = 0.0
        while True:
            with self.cv:
                while not self.done and (wait := self._next_s()) > 0:
                    self.cv.wait(wait)
                if self.done:
                    return
            try:
                self.write()
                self.error, retry_s = None, 0.0
            except OSError as exc:  # a full or read-only store: the bakes wait in memory, retried with backoff
                self.error, retry_s = exc, min(2 * retry_s, 30.0) if retry_s else 0.5
                with self.cv:
                    self.cv.wait_for(lambda: self.done, retry_s)
            except Exception as exc:  # counted; the thread goes on (a store gone is the committer's to report)
                if self.on_error is not None:
                    self.on_error(f"store bakes: {exc.__class__.__name__}: {exc}")

    def close(self) -> None:
        """Stop the thread and store every bake not stored yet (the store's fault kept in ``error``)."""
        with self.cv:
            self.done = True
            self.cv.notify_all()
        if self.thread.is_alive():
            self.thread.join()
        self.flush()

    def flush(self) -> None:
        """Store every bake not stored yet; a store that cannot be written is kept in ``error``, not raised."""
        try:
            self.write(everything=True)
        except OSError as exc:
            self.error = exc

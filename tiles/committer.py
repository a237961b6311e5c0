"""Checkpoints in a thread of their own, so that the thread that fuses never waits for zarr.

A :class:`TileCache` given a committer hands it a snapshot of each dirty tile and reserves the next version at once
(the tile's version counter moves on; the committer writes exactly that version, tiles in submission order). Until
a snapshot is written, a cache miss on its tile is served from the snapshot, not from the older state on disk.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Callable

from .grid import TileId
from .state import TileState
from .store import TileStore

__all__ = ["Committer"]


class Committer:
    """Writes submitted tile snapshots with :meth:`TileStore.commit_state`, in order, in a daemon thread.

    ``on_commit(tile, version)`` runs in the committer's thread after each commit. At most ``max_pending`` snapshots
    wait (a submit beyond that waits: memory stays bounded when the disk is slower than the frames).
    """

    def __init__(self, store: TileStore, on_commit: Callable[[TileId, int], None] | None = None,
                 max_pending: int = 16) -> None:
        self.store, self.on_commit, self.max_pending = store, on_commit, max_pending
        self.queue: deque[TileState] = deque()
        self.waiting: dict[TileId, tuple[TileState, int]] = {}  # newest snapshot per tile and the version it becomes
        self.cv = threading.Condition()
        self.busy = False
        self.closed = False
        self.error: BaseException | None = None
        self.commits = 0
        self.thread = threading.Thread(target=self._run, name="committer", daemon=True)
        self.thread.start()

    def submit(self, snapshot: TileState) -> int:
        """Queue ``snapshot`` (at its current version); returns the version it will be committed as."""
        with self.cv:
            while len(self.queue) >= self.max_pending and not self.closed:
                self.cv.wait(0.1)
            if self.error is not None:
                raise RuntimeError(f"the committer failed: {self.error}") from self.error
            target = snapshot.version + 1
            self.queue.append(snapshot)
            self.waiting[snapshot.tile] = (snapshot, target)
            self.cv.notify_all()
            return target

    def idle(self) -> bool:
        """Nothing queued and nothing being written."""
        with self.cv:
            return not self.queue and not self.busy

    def pending(self, tile: TileId) -> TileState | None:
        """A copy of the tile's newest uncommitted snapshot, at the version it will have, or None."""
        with self.cv:
            got = self.waiting.get(tile)
        if got is None:
            return None
        state = got[0].snapshot()
        state.version, state.dirty = got[1], False
        return state

    def _run(self) -> None:
        while True:
            with self.cv:
                while not self.queue and not self.closed:
                    self.cv.wait(0.5)
                if not self.queue and self.closed:
                    return
                snap = self.queue.popleft()
                self.busy = True
            try:
                version = self.store.commit_state(snap)
            except BaseException as exc:  # a failed write must not be mistaken for a checkpoint: stop taking more
                with self.cv:
                    self.error, self.busy, self.closed = exc, False, True
                    self.cv.notify_all()
                return
            with self.cv:
                if self.waiting.get(snap.tile, (None,))[0] is snap:
                    del self.waiting[snap.tile]
            if self.on_commit is not None:  # before busy ends: after drain(), every callback has run
                self.on_commit(snap.tile, version)
            with self.cv:
                self.busy = False
                self.commits += 1
                self.cv.notify_all()

    def drain(self, timeout_s: float | None = None) -> bool:
        """Wait until every submitted snapshot is written. Raises if a commit failed."""
        with self.cv:
            ok = self.cv.wait_for(lambda: (not self.queue and not self.busy) or self.error is not None, timeout_s)
            if self.error is not None:
                raise RuntimeError(f"the committer failed: {self.error}") from self.error
            return ok

    def close(self) -> None:
        self.drain()
        with self.cv:
            self.closed = True
            self.cv.notify_all()
        self.thread.join()

"""Checkpoints in a thread of their own, so that the thread that fuses never waits for zarr.

A :class:`TileCache` given a committer hands it a snapshot of each dirty tile and reserves the next version at once
(the tile's version counter moves on; the committer writes exactly that version, tiles in submission order). Until
a snapshot is written, a cache miss on its tile is served from the snapshot, not from the older state on disk.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable

from parkingtwin.errors import InputError
from parkingtwin.threads import lower_priority

from .grid import TileId
from .state import TileState
from .store import Fenced, StaleBase, TileStore

__all__ = ["Committer", "StoreError", "error_record"]


def error_record(store: TileStore, exc: BaseException) -> dict:
    """A failed store write for a status message: the path, the errno and the error's text."""
    return {"path": getattr(exc, "filename", None) or str(store.path), "errno": getattr(exc, "errno", None),
            "text": f"{exc.__class__.__name__}: {exc}"[:300]}


class StoreError(InputError):
    """The store cannot be written (a full or read-only disk, lost permissions): names the path and the errno."""

    @classmethod
    def of(cls, store: TileStore, exc: BaseException | None) -> StoreError:
        if isinstance(exc, InputError):  # (a store that is gone says so itself)
            return cls(exc.source, exc.fault, exc.hint)
        path = getattr(exc, "filename", None) or str(store.path)
        errno = getattr(exc, "errno", None)
        return cls(path, f"the tile store cannot be written ({getattr(exc, 'strerror', None) or exc}"
                         + (f", errno {errno})" if errno else ")"),
                   "free space or restore write access; the committed tiles are intact")

    def with_lost(self, tiles: list[TileId], frames_waiting: int = 0) -> StoreError:
        """The same error, saying what it cost: tiles whose newest fusion was not written, frames never fused."""
        lost = [f"{t[0]}_{t[1]}" for t in tiles]
        cost = (f"; not written: {len(lost)} tiles ({', '.join(lost[:6])}{', ...' if len(lost) > 6 else ''})" if lost
                else "") + (f"; {frames_waiting} frames were waiting" if frames_waiting else "")
        return StoreError(self.source, self.fault + cost, self.hint)


class Committer:
    """Writes submitted tile snapshots with :meth:`TileStore.commit_state`, in order, in a daemon thread.

    ``on_commit(tile, version, state)`` runs in the committer's thread after each commit (``state``: the snapshot
    just written, so that a bake need not read it back). At most ``max_pending`` snapshots
    wait (a submit beyond that waits: memory stays bounded when the disk is slower than the frames). A write that
    fails (a full or read-only disk) is retried, the same snapshot at the same version, after ``backoff_s[0]``
    seconds, doubling up to ``backoff_s[1]``; until one succeeds, :attr:`error` holds the failure (a commit writes a
    new version and moves the tile's pointer last, so a failed one leaves the committed state as it was).
    """

    def __init__(self, store: TileStore, on_commit: Callable[[TileId, int, TileState], None] | None = None,
                 max_pending: int = 16, backoff_s: tuple[float, float] = (0.5, 30.0),
                 give_up_s: float | None = None,
                 fence_of: Callable[[TileId], tuple[str, int] | None] | None = None,
                 on_fenced: Callable[[TileId, Fenced], None] | None = None) -> None:
        self.store, self.on_commit, self.max_pending, self.backoff_s = store, on_commit, max_pending, backoff_s
        # the ownership and epoch a tile is written under (a sharded worker's), and what to do when it is fenced off:
        # the snapshot is dropped, not retried (the range has a newer owner)
        self.fence_of, self.on_fenced = fence_of, on_fenced
        self.fenced: dict[TileId, str] = {}
        # what to do with a snapshot whose base another writer's commit replaced (StaleBase): None, retry it (a lone
        # writer: the error says so); a sharded worker drops it, loads the tile again and fuses its kept frames in
        self.on_lost: Callable[[TileId, StaleBase], None] | None = None
        self.give_up_s = give_up_s  # submit() and drain() raise StoreError once writes have failed this long
        self.error_since: float | None = None  # epoch seconds of the first failure of the current run of them
        self.failures = 0  # failed writes, all told
        self.queue: deque[TileState] = deque()
        self.waiting: dict[TileId, tuple[TileState, int]] = {}  # newest snapshot per tile and the version it becomes
        self.cv = threading.Condition()
        self.busy = False
        self.closed = False
        self.abandoned = False  # closed with snapshots unwritten: stop retrying
        self.error: BaseException | None = None  # the last failed write, until a write succeeds
        self.commits = 0
        self.thread = threading.Thread(target=self._run, name="committer", daemon=True)
        self.thread.start()

    def submit(self, snapshot: TileState) -> int:
        """Queue ``snapshot`` (labelled: :meth:`TileState.label`); returns the version it will be committed as."""
        with self.cv:
            while len(self.queue) >= self.max_pending and not self.closed:
                self._check_give_up()
                self.cv.wait(0.1)
            target = snapshot.label()
            # the fence the content was made under, not the one at its write: a snapshot queued before a range was
            # given up and taken back is refused, never written under the newer epoch
            if self.fence_of is not None:
                snapshot.fence = self.fence_of(snapshot.tile)
            self.queue.append(snapshot)
            self.waiting[snapshot.tile] = (snapshot, target)
            self.cv.notify_all()
            return target

    @property
    def nbytes(self) -> int:
        """Bytes of the snapshots queued or being written (at most ``max_pending`` of them)."""
        with self.cv:
            return sum(s.nbytes for s in self.queue)

    def has_room(self) -> bool:
        """Whether a :meth:`submit` now would not wait."""
        with self.cv:
            return len(self.queue) < self.max_pending

    def idle(self) -> bool:
        """Nothing queued and nothing being written."""
        with self.cv:
            return not self.queue and not self.busy

    def label(self, tile: TileId) -> tuple[int, int] | None:
        """The version and frames of the tile's newest uncommitted snapshot (not copied), or None (also, as
        :meth:`pending`, for one made under another fence than the tile's now)."""
        with self.cv:
            got = self.waiting.get(tile)
        if got is None or (self.fence_of is not None and got[0].fence != self.fence_of(tile)):
            return None
        return got[1], got[0].frames

    def pending(self, tile: TileId) -> TileState | None:
        """A copy of the tile's newest uncommitted snapshot, at the version it will have, or None (also for one made
        under another fence than the tile's now: it will be refused)."""
        with self.cv:
            got = self.waiting.get(tile)
        if got is None or (self.fence_of is not None and got[0].fence != self.fence_of(tile)):
            return None
        state = got[0].snapshot()
        state.version = state.committed = got[1]
        state.dirty = state.unsaved = False
        return state

    def _run(self) -> None:
        lower_priority()  # the frames first: see parkingtwin.threads
        delay = self.backoff_s[0]
        while True:
            with self.cv:
                while not self.queue and not self.closed:
                    self.cv.wait(0.5)
                if not self.queue and self.closed:
                    return
                snap = self.queue[0]  # taken off the queue only once it is written
                self.busy = True
            try:
                fence = snap.fence  # (a store-like sink has no fences)
                version = self.store.commit_state(snap, fence) if fence else self.store.commit_state(snap)
            except Exception as exc:  # a failed write is not a checkpoint: keep the snapshot, retry it later
                if self._refused(snap, exc):
                    continue
                with self.cv:
                    self.error, self.busy = exc, False
                    self.error_since = self.error_since or time.time()
                    self.failures += 1
                    self.cv.notify_all()
                    self.cv.wait(delay)  # a close() cuts the wait short
                    if self.abandoned:
                        return
                delay = min(2 * delay, self.backoff_s[1])
                continue
            delay = self.backoff_s[0]
            with self.cv:
                self.queue.popleft()
                self.error, self.error_since = None, None
                if self.waiting.get(snap.tile, (None,))[0] is snap:
                    del self.waiting[snap.tile]
            if self.on_commit is not None:  # before busy ends: after drain(), every callback has run
                self.on_commit(snap.tile, version, snap)
            with self.cv:
                self.busy = False
                self.commits += 1
                self.cv.notify_all()

    def _refused(self, snap: TileState, exc: Exception) -> bool:
        """Drop ``snap`` for good when the store refused it for what it is: fenced off (another worker owns the tile
        now), or, with :attr:`on_lost`, its base replaced by another writer's commit; then run the hook. False for
        any other failure (retried)."""
        if isinstance(exc, Fenced):
            hook = self.on_fenced
        elif isinstance(exc, StaleBase) and self.on_lost is not None:
            hook = self.on_lost
        else:
            return False
        with self.cv:
            self.queue.popleft()
            if self.waiting.get(snap.tile, (None,))[0] is snap:
                del self.waiting[snap.tile]
            if isinstance(exc, Fenced):
                self.fenced[snap.tile] = str(exc)
        if hook is not None:  # before busy ends: idle() is never true with the hook's news not yet told
            hook(snap.tile, exc)
        with self.cv:
            self.busy = False
            self.cv.notify_all()
        return True

    def _check_give_up(self) -> None:
        if (
            self.give_up_s is not None
            and self.error_since is not None
            and time.time() - self.error_since > self.give_up_s
        ):
            raise StoreError.of(self.store, self.error)

    def store_error(self) -> dict | None:
        """The current failure for a status message: path, errno, text, since (epoch s), failures; None when well."""
        with self.cv:
            exc = self.error
            if exc is None:
                return None
            return {**error_record(self.store, exc), "since": self.error_since, "failures": self.failures,
                    "unsaved_tiles": len({s.tile for s in self.queue})}

    def drain(self, timeout_s: float | None = None) -> bool:
        """Wait until every submitted snapshot is written (a failing store is retried meanwhile); False on timeout.
        Raises :class:`StoreError` when writes have failed for longer than ``give_up_s``."""
        end = None if timeout_s is None else time.monotonic() + timeout_s
        with self.cv:
            while (self.queue or self.busy) and self.thread.is_alive():  # a dead thread writes nothing more
                self._check_give_up()
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self.cv.wait(0.5 if left is None else min(0.5, left))
            return True

    def unsaved(self) -> list[TileId]:
        """The tiles whose snapshots are not written yet."""
        with self.cv:
            return sorted({s.tile for s in self.queue})

    def close(self, timeout_s: float | None = None) -> list[TileId]:
        """Write what is queued and stop the thread. With ``timeout_s``, give up on a store that stays unwritable
        that long; returns the tiles whose snapshots were not written (empty when all were)."""
        self.drain(timeout_s)
        with self.cv:
            self.closed = True
            lost = sorted({s.tile for s in self.queue})
            self.abandoned = bool(lost)
            self.cv.notify_all()
        self.thread.join()
        return lost

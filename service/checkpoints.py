"""The worker's persistence, on its fuse thread: every ``bake_every_s`` the tiles fused since the last checkpoint go,
labelled, to the bake thread (which reads them in memory), and every ``commit_every_s`` a snapshot of each tile
changed since the last commit goes to the committer (which writes it in its own thread). Also the neighbours a
change reaches across a border, a tile's reset, and the closing checkpoint."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from parkingtwin.geometry import Surface
from parkingtwin.params import ServiceParams
from parkingtwin.tiles.bake import neighbour_reach
from parkingtwin.tiles.cache import TileCache
from parkingtwin.tiles.committer import Committer, StoreError
from parkingtwin.tiles.grid import TileId
from parkingtwin.tiles.halo import wall_reach
from parkingtwin.tiles.shown_exposure import merge_shown_exposure
from parkingtwin.tiles.state import Changes, FrameLog
from parkingtwin.tiles.store import TileStore

from .baker import Baker
from .ingest import Ingest, store_gone
from .ledger import Ledger

__all__ = ["LIVE_STEP_EV", "Checkpoints"]

LIVE_STEP_EV = 0.125  # the shown exposure moves live only by this many stops (a move bakes every tile again)


class Checkpoints:
    """Checkpoints of ``cache`` (the fused tiles) to ``baker`` and ``committer``, as ``service``'s ``bake_every_s``,
    ``commit_every_s`` and ``commit_idle_s`` say (:meth:`turn`). ``on_mark`` runs at each committing checkpoint,
    before its commits (a sharded worker marks what its ranges will hold).
    ``occupancy_error``: the occupancy's last failed write (retried at the next checkpoint)."""

    def __init__(self, store: TileStore, cache: TileCache, committer: Committer, baker: Baker, ledger: Ledger,
                 ingest: Ingest, service: ServiceParams = ServiceParams()) -> None:
        self.store, self.cache, self.committer, self.baker = store, cache, committer, baker
        self.ledger, self.ingest, self.service = ledger, ingest, service
        self.last_bake = self.last_commit = time.monotonic()  # the last bake checkpoint and commit round started
        self.on_mark: Callable[[], None] | None = None  # at each committing checkpoint, before its commits
        self.occupancy_error: OSError | None = None
        self.commit_soon = threading.Event()  # set by wait_baked(): the next checkpoint commits
        self.to_commit: list[TileId] = []  # the commit round's tiles not yet handed to the committer
        self.exposures_unsaved = False  # the store's histogram of exposures has frames not yet written

    def turn(self, now: float, last_frame: float, bake_ready: Callable[[], bool]) -> None:
        """One turn of the serving loop (``now``, ``last_frame``: when the last frame was taken, monotonic s): every
        ``bake_every_s``, once ``bake_ready()``, a checkpoint, committing when a commit is due; a commit round alone
        when one is due while the bake is busy; the commit round's next tiles as the committer has room."""
        sp = self.service
        if last_frame > self.last_commit and now - last_frame >= sp.commit_idle_s:
            self.commit_soon.set()  # quiet: commit now, not at commit_every_s (robots wait for it)
        bake = now - self.last_bake >= sp.bake_every_s and bake_ready()
        commit = self._commit_due(now)
        if bake:
            with self.ledger.lock:
                self.ledger.stats.checkpoint_deferred_s += now - self.last_bake - sp.bake_every_s
        if bake or commit:  # (with the bake busy, the commit does not wait for its round)
            self.guarded(commit, bake)
            self.last_bake = time.monotonic() if bake else self.last_bake
        if commit:
            self.commit_soon.clear()
            self.last_commit = time.monotonic()
        self.commit_some()

    def _commit_due(self, now: float) -> bool:
        """Whether the tiles changed since the last commit go to the committer now: ``commit_every_s`` after the last
        (or when asked, :attr:`commit_soon`), once the committer has written the last round."""
        due = now - self.last_commit >= self.service.commit_every_s or self.commit_soon.is_set()
        return due and self.committer.idle() and not self.committing

    def checkpoint(self, commit: bool = True) -> list[TileId]:
        """Hand the tiles fused since the last checkpoint, labelled, to the bake thread, and with ``commit`` a
        snapshot of every tile changed since the last commit to the committer. Returns the tiles handed to the bake."""
        if self.ingest.occupancy is not None:
            self.ingest.occupancy.checkpoint()
        t0 = time.perf_counter()
        self.show_exposure(persist=commit)
        self.reach_neighbours()
        tiles = sorted(self.cache.dirty)
        self.cache.dirty.clear()
        handed, offers = time.time(), {}
        for t in tiles:
            offers[t] = offer = self.cache.offer(t)
            self.baker.expect(t, offer.version, self.ledger.take_pending(t), handed)
        if commit:
            self.commit()
        self.baker.offer(offers)
        with self.ledger.lock:
            self.ledger.stats.checkpoint_s += time.perf_counter() - t0
        return tiles

    def commit(self) -> None:
        """Start a commit round: the tiles changed since the last commit (evictions went to the committer already)
        are snapshotted and handed to the committer as it has room (:meth:`commit_some`, every turn of the serving
        loop), so that the fuse thread never waits for the disk: on the whole floor a round is 40 tiles of 26 MB,
        10 to 20 s of writing. Also while a bake round runs: the commits, and with them the robots' acks, do not
        wait for it."""
        if self.on_mark is not None:
            self.on_mark()
        self.to_commit = [t for t, state in self.cache.tiles.items() if state.unsaved]
        self.commit_some()

    def commit_some(self, block: bool = False) -> None:
        """Hand the round's next tiles to the committer while it has room (``block``: all of them, waiting for
        room): each snapshotted as it is then, so holding at least what the round's mark says."""
        while self.to_commit and (block or self.committer.has_room()):
            self.cache.commit(self.to_commit.pop())

    @property
    def committing(self) -> bool:
        """Whether a commit round has tiles not yet handed to the committer (until then no commit is settled)."""
        return bool(self.to_commit)

    def guarded(self, commit: bool, bake: bool = True) -> None:
        """:meth:`checkpoint` (``bake`` false: :meth:`commit`) in the serving loop: a failed occupancy write is kept
        for the next one, and a store gone under the worker is reported (the fused tiles wait in memory); anything
        else is a bug and raises."""
        try:
            if bake:
                self.checkpoint(commit)
            else:
                self.commit()
            self.occupancy_error = None
        except OSError as exc:
            self.occupancy_error = exc
        except Exception:
            if (gone := store_gone(self.store)) is None:
                raise
            self.occupancy_error = gone

    def show_exposure(self, persist: bool) -> None:
        """The exposures estimated for the frames fused since the last checkpoint go into the store's histogram
        (:mod:`parkingtwin.tiles.shown_exposure`; written with ``persist``, the commit rounds). Where the exposure
        the twin is shown at moved by :data:`LIVE_STEP_EV`, every fused tile in memory is baked again with this
        checkpoint (a new label, committed too: a stored bake names a stored state)."""
        with self.ledger.lock:
            hist, self.ledger.exposures = self.ledger.exposures, {}
        if not hist and not (persist and self.exposures_unsaved):
            return
        try:
            _, moved = merge_shown_exposure(self.store, hist, LIVE_STEP_EV, persist=persist)
            self.exposures_unsaved = not (persist or moved)
        except OSError:  # a full or read-only store: the frames' exposures wait for the next checkpoint
            with self.ledger.lock:
                for b, n in hist.items():
                    self.ledger.exposures[b] = self.ledger.exposures.get(b, 0) + n
            raise
        if moved:
            for t, state in self.cache.tiles.items():
                if state.frames:
                    with state.lock:
                        state.dirty = state.unsaved = True
                    self.cache.dirty.add(t)

    def reach_neighbours(self) -> None:
        """A floor, ceiling or wall changed within the seam filter's reach of a border (a wall: of the end where it
        runs on into the next tile) changes the bake of the (fused, cached) tile across it: that tile is marked
        changed there and baked with this checkpoint, under a new label. A wall changed beyond the seams' reach but
        within the wall inference's changes only the neighbour's inferred walls: inferred again when idle."""
        for t in list(self.cache.dirty):
            state = self.cache.tiles.get(t)
            if state is None:
                continue
            for nb, changes in self._reach(t, state.changed):
                other = self.cache.tiles.get(nb)
                if other is not None and other.frames:
                    other.changed = other.changed | changes
                    # the same sums, a new bake: a new label, committed too (a stored bake names a stored state)
                    other.dirty = other.unsaved = True
                    self.cache.dirty.add(nb)

    def _reach(self, t: TileId, changed: Changes) -> list[tuple[TileId, Changes]]:
        """The neighbours of ``t`` whose bake ``changed`` reaches, with what changes there."""
        live = self.baker.live
        reach = []
        if changed.floor is not None:
            reach += [(nb, Changes(floor=rect)) for nb, rect in
                      neighbour_reach(t, changed.floor, self.store.floor_n, live.r).items()]
        if changed.ceiling is not None:
            reach += [(nb, Changes(ceiling=rect)) for nb, rect in
                      neighbour_reach(t, changed.ceiling, live.nc, live.r_ceiling).items()]
        if changed.wall is not None:  # (a neighbour's strips that run on into the changed ones)
            seams = wall_reach(self.store, t, changed.wall, live.r_wall)
            inferred = wall_reach(self.store, t, changed.wall, live.r_wall_infer)
            again = {nb: span for nb, span in inferred.items() if nb not in seams
                     and not self.baker.reinfer(nb, {Surface.WALL})}
            reach += [(nb, Changes(wall=span)) for nb, span in {**seams, **again}.items()]
        return reach

    def wait_baked(self, timeout_s: float = 60.0) -> bool:
        """Block until everything fused so far has been checkpointed, committed, baked and published."""
        end = time.monotonic() + timeout_s
        self.commit_soon.set()  # the next checkpoint commits too, whenever the last one was
        while (self.cache.dirty or self.ledger.pending or self.commit_soon.is_set() or self.to_commit) \
                and time.monotonic() < end:
            time.sleep(0.02)
        return self.bakes_done(max(end - time.monotonic(), 0.0)) and not self.cache.dirty

    def bakes_done(self, timeout_s: float = 60.0) -> bool:
        """Block until everything checkpointed has been committed, baked and published (the fuse thread may call
        it: it does not wait for a checkpoint)."""
        self.committer.drain(timeout_s)
        return self.baker.wait(timeout_s)

    def heal_bakes(self, tiles: list[TileId]) -> list[TileId]:
        """Of ``tiles`` (a range just taken), those whose stored bake is not of their committed state (a writer
        fenced off between a bake and its commit) are baked and committed again, under a new label, at the next
        checkpoint. Returns them."""
        stray = [t for t in tiles if int(self.store.state_info(t).get("version", 0)) != self.store.baked_version(t)]
        for t in stray:
            state = self.cache.get(t)  # (its label starts above the stray bake's)
            with state.lock:
                state.dirty = state.unsaved = True
            self.cache.dirty.add(t)
        return stray

    def remove(self, tile: TileId, tombstone: Callable[[TileId], None]) -> None:
        """Forget a tile's fused colours (e.g. after the floor was repainted): an empty state is committed, its bakes
        are deleted and ``tombstone`` publishes that; the tile comes back with the next frame that sees it. Its
        frame log is cleared too, so frames sent again are fused again."""
        self.bakes_done()  # no bake of this tile in flight (only this thread checkpoints)
        self.baker.forget(tile)
        state = self.cache.get(tile)
        with state.lock:
            for acc in (state.floor, state.wall, state.ceiling):
                acc.zero_()
        state.log = FrameLog()
        state.dirty = state.unsaved = True
        self.cache.flush()
        self.committer.drain()
        self.baker.forget(tile)  # the empty state is not baked: the tombstone says what there is
        self.cache.dirty.discard(tile)
        self.store.delete_baked(tile)
        self.ingest.session_log = FrameLog()  # frames may be sent again for this tile; the other tiles' logs hold
        tombstone(tile)
        self.ledger.take_pending(tile)

    def last(self, retry_s: float) -> bool:
        """The closing checkpoint and its commits (an unwritable store retried for ``retry_s``); whether they were
        written."""
        try:
            self.checkpoint()
            self.commit_some(block=True)
            return self.committer.drain()
        except StoreError:
            return False
        except OSError as exc:
            self.occupancy_error = exc
            return self.committer.drain(retry_s)
        except Exception:  # a store gone under the worker fails its reads anywhere (a tile's samples, a mesh)
            if store_gone(self.store) is None:
                raise
            return False

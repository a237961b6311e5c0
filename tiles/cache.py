"""A bounded LRU of tile states on the compute device. Eviction checkpoints dirty tiles; memory stays bounded by the
budget whatever the size of the lot."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch

from parkingtwin.memory import set_mmap_threshold

from .committer import Committer
from .grid import TileId
from .state import BakeOffer, Changes, Observations, TileState
from .store import TileLock, TileStore

__all__ = ["CacheStats", "TileCache"]


# Tile states are tens of MB each; with glibc's default sliding threshold, freed states are recycled from the heap and
# the process grew by 51 % between 1,000 and 10,000 streamed frames (benchmarks/bench_store.py) under a fixed cache
# budget; with a fixed threshold (1 MB when measured) the growth stayed within a few per cent (not repeated at 4 MB).
# Not lower than 4 MB (16 MB: a 1280 x 720 frame's float arrays too stay on the heap): a frame's arrays of one value per
# observation (130,000 int64 at 640 x 360: 1 MB) must come from
# the heap, or each is faulted in afresh every frame (1 MB cost 5 to 10 ms a frame at 640 x 360). And the free heap is
# kept up to 256 MB: with glibc's 128 kB trim threshold the heap's top went back to the system after each frame and
# its temporaries were faulted in again (910 faults and 1.0 ms of accumulation a frame at 640 x 360; 36 with it).
set_mmap_threshold(16 << 20, 256 << 20)


@dataclass
class CacheStats:
    hits: int = 0
    misses: int = 0
    evictions: int = 0
    flushes: int = 0
    bytes_flushed: int = 0


class TileCache:
    """Tile states of one store on one device, at most ``budget_mb`` of accumulators (at least one tile is kept, and
    every tile of the frame being fused: :meth:`holding`).

    The cache is the tiles' writer: it takes each tile's lock when it first loads the tile and keeps it until
    :meth:`close`, so no other process writes the same tile meanwhile.
    """

    def __init__(self, store: TileStore, budget_mb: float = 512.0, device: torch.device | str = "cpu",
                 committer: Committer | None = None) -> None:
        self.store, self.device = store, torch.device(device)
        self.committer = committer  # checkpoints in another thread (tiles/committer.py); None: written here
        self.budget = int(budget_mb * 2**20)
        self.tiles: OrderedDict[TileId, TileState] = OrderedDict()
        self.locks: dict[TileId, TileLock] = {}
        self.stats = CacheStats()
        self.dirty: set[TileId] = set()  # fused since their last bake (the bake job clears it)
        self.held: frozenset[TileId] = frozenset()  # the tiles of the frame being fused (:meth:`holding`)

    @property
    def nbytes(self) -> int:
        return sum(s.nbytes for s in self.tiles.values())

    def get(self, tile: TileId) -> TileState:
        """The tile's state, loaded from the store on a miss (least recently used tiles are evicted first)."""
        state = self.tiles.get(tile)
        if state is not None:
            self.tiles.move_to_end(tile)
            self.stats.hits += 1
            return state
        self.stats.misses += 1
        if tile not in self.locks:
            self.locks[tile] = self.store.lock(tile)
        state = self.committer.pending(tile) if self.committer is not None else None
        if state is None:
            state = self.store.load_state(tile, self.device)
            # a bake may carry a label the store never committed (a worker stopped between a live bake and its
            # commit): new labels start above it, so that no label names two contents
            state.version = max(state.version, self.store.baked_version(tile))
            state.changed = Changes.whole(state)  # since its last bake: not known here
        self.tiles[tile] = state
        self._evict(keep=tile)
        return state

    def fuse(self, tile: TileId, robot: str, seq: int, obs: Observations | None = None) -> bool:
        """Fuse one frame's observations of ``tile`` (per surface, see :meth:`TileState.fuse`); False for a replayed
        frame."""
        state = self.get(tile)
        with state.lock:
            fused = state.fuse(robot, seq, obs)
        if fused:
            self.dirty.add(tile)
        return fused

    def _commit(self, state: TileState, leaving: bool = False) -> None:
        if self.committer is None:
            self.store.commit_state(state)
        elif leaving:  # no copy needed: nothing fuses into it any more, and the committer owns (and labels) it now
            self.committer.submit(state)
        else:
            with state.lock:  # (a bake may relabel it meanwhile: :meth:`relabel`)
                state.label()
                snapshot = state.snapshot()
                state.committed, state.unsaved = state.version, False  # the version the committer will write
            self.committer.submit(snapshot)
        self.stats.flushes += 1
        self.stats.bytes_flushed += state.nbytes

    def offer(self, tile: TileId) -> BakeOffer:
        """The tile to bake, labelled: its own state (held weakly, not copied: a bake reads it under its lock) with
        what changed since the last offer; for a tile no longer cached, the label of its snapshot or committed state,
        in full, and no state (the bake reads it with :meth:`newest`)."""
        state = self.tiles.get(tile)
        if state is not None:
            with state.lock:
                return BakeOffer.of(state, state.label(), state.take_changed())
        label = self.committer.label(tile) if self.committer is not None else None
        if label is None:
            info = self.store.state_info(tile)
            label = int(info.get("version", 0)), int(info.get("frames", 0))
        return BakeOffer(tile, *label, None)

    def newest(self, tile: TileId) -> TileState:
        """The tile's newest state: the cached one, else as a miss would load it (its snapshot waiting for the
        committer, or the store's) but not cached: for a bake whose offer's state was evicted. Thread-safe."""
        state = self.tiles.get(tile)
        if state is None and self.committer is not None:
            state = self.committer.pending(tile)
        return state if state is not None else self.store.load_state(tile, self.device)

    def relabel(self, tile: TileId, version: int) -> int | None:
        """A new label for a held tile's content that has not changed since it was labelled ``version``: for a bake
        of the same frames that shows more than the bake labelled ``version`` did (the live bake's inference, done
        when the bake thread is idle), so that watchers, which take only newer labels, take it. None when the content
        changed since (its next offer brings a bake of its own) or the tile is no longer held. The state is committed
        again under the new label at the next checkpoint (a stored bake names a stored state). Thread-safe."""
        state = self.tiles.get(tile)
        if state is None:
            return None
        with state.lock:
            if state.dirty or state.version != version:
                return None
            state.dirty = state.unsaved = True
            return state.label()

    @contextmanager
    def holding(self, tiles: Iterable[TileId]) -> Iterator[None]:
        """Keep ``tiles`` (those one frame fuses into) through the evictions meanwhile, over the budget if need be.

        A frame that sees more tiles than the budget holds would otherwise evict, tile by tile, the tiles the next
        frame needs again: LRU under such a cyclic scan misses every time (the blind baseline on the ICPARK region:
        576 ms a frame in 512 MB, most of it reloading). Memory stays bounded: by the budget or one frame's tiles."""
        self.held = frozenset(tiles)
        try:
            yield
        finally:
            self.held = frozenset()

    def _evict(self, keep: TileId) -> None:
        """Least recently used first, down to the budget; never ``keep`` (just loaded) or a held tile."""
        total = self.nbytes
        for tile in [t for t in self.tiles if t != keep and t not in self.held]:
            if total <= self.budget:
                break
            state = self.tiles.pop(tile)
            total -= state.nbytes
            if state.unsaved:
                self._commit(state, leaving=True)
            self.stats.evictions += 1

    def forget(self, tiles: Iterable[TileId]) -> None:
        """Drop the cached states of ``tiles`` unwritten and release their locks: the next :meth:`get` loads them
        from the store again (a range taken back after another writer had it: what this cache held is stale)."""
        for tile in tiles:
            self.tiles.pop(tile, None)
            self.dirty.discard(tile)
            lock = self.locks.pop(tile, None)
            if lock is not None:
                lock.release()

    def commit(self, tile: TileId) -> bool:
        """Checkpoint the cached tile if it changed since its last checkpoint; whether it did (False: not cached, or
        nothing new: an evicted tile was checkpointed when it left)."""
        state = self.tiles.get(tile)
        if state is None or not state.unsaved:
            return False
        self._commit(state)
        return True

    def flush(self) -> int:
        """Checkpoint every tile of the cache changed since its last checkpoint. Returns how many were written."""
        n = 0
        for state in self.tiles.values():
            if state.unsaved:
                self._commit(state)
                n += 1
        return n

    def close(self) -> None:
        """Flush (and wait for the committer to write it all), then release every tile lock."""
        self.flush()
        if self.committer is not None:
            self.committer.drain()
        for lock in self.locks.values():
            lock.release()
        self.locks.clear()
        self.tiles.clear()

    def __enter__(self) -> "TileCache":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

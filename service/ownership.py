"""A sharded worker's ownership of its tiles, on the fuse thread: the ranges it holds (service/shards.py), the frames
it keeps for a peer's takeover, what its checkpoints hold, the takeover of a range whose owner is gone, the range
given up when the store fences a commit off, and the hand-off of kept frames to an owner that lacks them.

A hand-off mends what a partition does: while the workers are cut apart each fuses only the frames of the robots on
its side, and both take over the other's ranges (the store's epochs fence the older owner off). Once they meet again,
each owner's status says which frames its checkpoints hold; a frame a peer kept that the owner still lacks
``handoff_after_s`` after it arrived is put to the owner's hand-off key, and fused into the owner's tiles like any
frame (each tile's frame log skipping what it holds)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from parkingtwin.tiles.committer import Committer
from parkingtwin.tiles.grid import TileId, tile_key
from parkingtwin.tiles.store import TileStore

from .checkpoints import Checkpoints
from .durable import Durable
from .ingest import Ingest
from .ledger import Ledger
from .messages import FrameMessage
from .shards import ReplayBuffer, Shards

__all__ = ["HandoffPolicy", "Ownership"]


@dataclass(frozen=True)
class HandoffPolicy:
    """A kept frame a peer lacks ``after_s`` after it arrived is offered to it, again every ``again_s`` while it still
    lacks it; at most ``per_round`` frames a round, one round every ``every_s`` (a healed partition's backlog goes in
    steps the peer's inbox takes)."""

    after_s: float = 5.0
    again_s: float = 10.0
    per_round: int = 16
    every_s: float = 0.5


class Ownership:
    """``shards`` (not started) and the ``replay`` buffer, wired into ``ingest`` (the tiles it may write, the frames
    kept) and the ``committer`` (each commit's fence) by :meth:`start`. ``on_taken(range, tiles)`` runs after a
    takeover has fused the kept frames into the range's tiles. ``durable``: the frames this worker's written
    checkpoints hold per range it owns, told to the peers in the status (the worker tells it of the frames handled
    and refused); ``hand_off`` sends a kept frame to a peer that lacks it."""

    def __init__(self, shards: Shards, replay: ReplayBuffer, store: TileStore, ingest: Ingest,
                 checkpoints: Checkpoints, committer: Committer, ledger: Ledger,
                 on_taken: Callable[[int, list[TileId]], None]) -> None:
        self.shards, self.replay, self.store, self.ingest = shards, replay, store, ingest
        self.checkpoints, self.committer, self.ledger, self.on_taken = checkpoints, committer, ledger, on_taken
        self.durable = Durable(self._owned, lambda: self.shards.n)
        self.hand_off: Callable[[str, str, bytes], None] | None = None  # (peer, robot, message): Transport.hand_off
        self.handoff = HandoffPolicy()
        self.reloads: list[dict] = []  # tiles loaded again after another writer's commit replaced their base
        self._stale: set[TileId] = set()  # such tiles, from the committer's thread, for the fuse thread
        self._stale_lock = threading.Lock()
        self._offered: dict[tuple[str, str, int], float] = {}  # (peer, robot, seq) -> when last offered
        self._last_offer = 0.0

    def start(self) -> Ownership:
        self.committer.fence_of, self.committer.on_fenced = self.shards.fence_of, self._fenced
        self.committer.on_lost = self._lost
        stored = self.checkpoints.baker.stored
        stored.fence_of = lambda tile: self.shards.fence_of(tile) if tile in self.shards.tiles else None
        stored.on_fenced = self._fenced
        self.shards.start()
        self.ingest.tiles = lambda: self.shards.tiles
        self.ingest.keep = self._keep
        return self

    def _owned(self) -> set[int]:
        with self.shards.lock:
            return set(self.shards.owned)

    def _keep(self, received: float, key: str, msg: FrameMessage, data: bytes) -> None:
        self.replay.add(received, key, msg.robot, msg.seq, data)

    def _fenced(self, tile: TileId, exc: Exception) -> None:
        """The store refused a commit of ``tile``: its range has a newer owner (it took the range while this worker
        was cut off). Give the range up (committer thread): no more fusing or commits into it; the status's
        ``shard.fenced`` says when and why. Its frames are the new owner's to fuse (it replays what it keeps)."""
        self.shards.give_up(tile, str(exc))

    def _lost(self, tile: TileId, exc: Exception) -> None:
        """The store refused a commit of ``tile`` because another writer's commit replaced its base (committer
        thread): an owner fenced off a moment after a takeover whose last commit landed after this worker had loaded
        the tile. :meth:`round` loads it again and fuses the kept frames into it."""
        with self._stale_lock:
            self._stale.add(tile)

    def _reload(self) -> None:
        """Load the tiles another writer's commit made stale again and fuse every kept frame into them (each tile's
        frame log skips the frames the store's copy holds)."""
        with self._stale_lock:
            tiles, self._stale = self._stale, set()
        if not tiles:
            return
        self.durable.spoil()  # the checkpoint whose commit was dropped holds less than its mark says
        tiles = {t for t in tiles if t in self.shards.tiles}
        if not tiles:
            return
        self.checkpoints.cache.forget(tiles)
        again = self.ingest.fuse_again(list(self.replay.items), frozenset(tiles), "a tile loaded again")
        self.reloads.append({"tiles": sorted(tile_key(t) for t in tiles), "frames_fused_again": again,
                             "at": time.time()})

    def round(self) -> None:
        """Say how far this worker's checkpoints are written, forget the frames every other owner has committed, and
        take the ranges whose owner is gone."""
        # (a dropped commit's news is told before the committer is idle; a commit round not all handed over yet
        # holds less than its mark)
        idle = self.committer.idle() and not self.checkpoints.committing
        self._reload()
        if idle:
            self.durable.written()
        self.shards.prune(self.replay, self.durable.settled)
        now = time.monotonic()
        if self.hand_off is not None and now - self._last_offer >= self.handoff.every_s:
            self._last_offer = now
            self.offer(now)
        for r, last, waited in self.shards.poll():
            self.take_over(r, last, waited)

    def offer(self, now: float) -> int:
        """Hand the kept frames an owner lacks ``handoff.after_s`` after they arrived to it (at most ``per_round``,
        each again only after ``again_s``). Returns how many were sent."""
        p, sent = self.handoff, 0
        arrived_by = time.time() - p.after_s
        for peer, ranges in self.shards.lacking().items():
            for received, _key, robot, seq, data in self.replay.items:
                if received > arrived_by or sent >= p.per_round:
                    break
                last = self._offered.get((peer, robot, seq))
                if all((robot, seq) in held for held in ranges.values()) or (
                        last is not None and now - last < p.again_s):
                    continue
                self.hand_off(peer, robot, data)
                self._offered[(peer, robot, seq)] = now
                sent += 1
        if len(self._offered) > 4 * len(self.replay.items) + 1024:  # forget the offers of frames no longer kept
            kept = {(it[2], it[3]) for it in self.replay.items}
            self._offered = {k: t for k, t in self._offered.items() if k[1:] in kept}
        return sent

    def take_over(self, r: int, last: str, waited_s: float) -> None:
        """Own range ``r``: its tiles resume from their last checkpoint (a dead writer's commit claims dropped), and
        every kept frame is fused again into them; each tile's frame log skips the frames it holds already. A tile
        the last owner left with a bake not of its committed state is baked again."""
        t0 = time.monotonic()
        # what this worker still queued for the range under an older ownership carries that ownership's epoch (the
        # store refuses it); what it cached of the range (one it was fenced off and now takes back) is stale: the
        # tiles resume from the store
        tiles = self.shards.take(r)
        self.checkpoints.cache.forget(tiles)
        for t in tiles:
            self.store.release_claims(t)
        kept = list(self.replay.items)
        again = self.ingest.fuse_again(kept, frozenset(tiles), f"takeover of range {r}")
        self.durable.seed(r, [(robot, seq) for _, _, robot, seq, _ in kept])  # the kept ones, fused again now
        rebaked = self.checkpoints.heal_bakes(tiles)
        self.on_taken(r, tiles)
        self.shards.takeovers.append({"range": r, "from": last, "tiles": len(tiles), "frames_fused_again": again,
                                      "bakes_healed": len(rebaked),
                                      "orphaned_s": round(waited_s, 2), "took_s": round(time.monotonic() - t0, 2),
                                      "at": time.time()})

    def status(self) -> dict:
        """The status's ``shard`` part: the ranges held, the owners, the takeovers, what this worker's
        checkpoints hold (``settled``: range -> robot -> runs of seqs; ``committed_through``: robot -> the newest),
        the frames it keeps for a takeover and the hand-offs (sent, received, known)."""
        r = self.replay
        with self.ledger.lock:
            elsewhere = self.ledger.stats.frames_elsewhere
            handoffs = dict(self.ledger.stats.handoffs)
        newest: dict[str, int] = {}
        settled = self.durable.settled
        for held in settled.values():
            for robot, seq in held.newest().items():
                newest[robot] = max(seq, newest.get(robot, -1))
        return {"shard": {**self.shards.status(), "settled": {str(r): h.to_wire() for r, h in settled.items()},
                          "committed_through": newest, "frames_elsewhere": elsewhere,
                          "replay_frames": len(r.items), "replay_mb": round(r.bytes / 2**20, 1),
                          "replay_overflow": r.overflow, "handoffs": handoffs, "reloads": list(self.reloads)}}

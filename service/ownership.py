"""A sharded worker's ownership of its tiles, on the fuse thread: the ranges it holds (service/shards.py), the frames
it keeps for a peer's takeover, how far its checkpoints are written, the takeover of a range whose owner is gone, and
the range given up when the store fences a commit off."""

from __future__ import annotations

import time
from collections.abc import Callable

from parkingtwin.tiles.committer import Committer
from parkingtwin.tiles.grid import TileId
from parkingtwin.tiles.store import TileStore

from .checkpoints import Checkpoints
from .ingest import Ingest
from .ledger import Ledger
from .messages import FrameMessage
from .shards import ReplayBuffer, Shards

__all__ = ["Ownership"]


class Ownership:
    """``shards`` (not started) and the ``replay`` buffer, wired into ``ingest`` (the tiles it may write, the frames
    kept) and the ``committer`` (each commit's fence) by :meth:`start`. ``on_taken(range, tiles)`` runs after a
    takeover has fused the kept frames into the range's tiles. ``committed_through``: robot -> the newest seq this
    worker's written checkpoints hold, told to the peers in the status."""

    def __init__(self, shards: Shards, replay: ReplayBuffer, store: TileStore, ingest: Ingest,
                 checkpoints: Checkpoints, committer: Committer, ledger: Ledger,
                 on_taken: Callable[[int, list[TileId]], None]) -> None:
        self.shards, self.replay, self.store, self.ingest = shards, replay, store, ingest
        self.checkpoints, self.committer, self.ledger, self.on_taken = checkpoints, committer, ledger, on_taken
        self.committed_through: dict[str, int] = {}

    def start(self) -> Ownership:
        self.committer.fence_of, self.committer.on_fenced = self.shards.fence_of, self._fenced
        self.shards.start()
        self.ingest.tiles = lambda: self.shards.tiles
        self.ingest.keep = self._keep
        return self

    def _keep(self, received: float, key: str, msg: FrameMessage, data: bytes) -> None:
        self.replay.add(received, key, msg.robot, msg.seq, data)

    def _fenced(self, tile: TileId, exc: Exception) -> None:
        """The store refused a commit of ``tile``: its range has a newer owner (it took the range while this worker
        was cut off). Give the range up (committer thread): no more fusing or commits into it; the status's
        ``shard.fenced`` says when and why. Its frames are the new owner's to fuse (it replays what it keeps)."""
        self.shards.give_up(tile, str(exc))

    def round(self) -> None:
        """Say how far this worker's checkpoints are written, forget the frames every other owner has committed, and
        take the ranges whose owner is gone."""
        if self.committer.idle():
            self.committed_through = self.checkpoints.mark
        self.shards.prune(self.replay)
        for r, last, waited in self.shards.poll():
            self.take_over(r, last, waited)

    def take_over(self, r: int, last: str, waited_s: float) -> None:
        """Own range ``r``: its tiles resume from their last checkpoint (a dead writer's commit claims dropped), and
        every kept frame is fused again into them; each tile's frame log skips the frames it holds already."""
        t0 = time.monotonic()
        tiles = self.shards.take(r)
        for t in tiles:
            self.store.release_claims(t)
        again = self.ingest.fuse_again(list(self.replay.items), frozenset(tiles), f"takeover of range {r}")
        self.on_taken(r, tiles)
        self.shards.takeovers.append({"range": r, "from": last, "tiles": len(tiles), "frames_fused_again": again,
                                      "orphaned_s": round(waited_s, 2), "took_s": round(time.monotonic() - t0, 2),
                                      "at": time.time()})

    def status(self) -> dict:
        """The status's ``shard`` part: the ranges held, the owners, the takeovers, how far this worker's checkpoints
        are written (``committed_through``, robot -> seq) and the frames it keeps for a takeover."""
        r = self.replay
        with self.ledger.lock:
            elsewhere = self.ledger.stats.frames_elsewhere
        return {"shard": {**self.shards.status(), "committed_through": dict(self.committed_through),
                          "frames_elsewhere": elsewhere, "replay_frames": len(r.items),
                          "replay_mb": round(r.bytes / 2**20, 1), "replay_overflow": r.overflow}}

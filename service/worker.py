"""The worker: frames in over zenoh, fused into the tile store, tile updates out.

Its jobs are parts of their own, each testable without the others: the zenoh side (service/transport.py: the frames
subscriber, whose callback checks a payload's size before it copies it into the inbox, one bounded queue per robot
served in turn, service/inbox.py; the queryables), the per-frame chain (service/ingest.py: decode, validate, fuse),
the persistence (service/checkpoints.py: every ``bake_every_s``, once the bake thread can take them, the dirty tiles
are checkpointed, baked and published; under overload bakes and their checkpoints are shed, not frames), the tile
updates out (service/updates.py), a sharded worker's ownership (service/ownership.py) and the status
(service/status.py), all counting in one ledger (service/ledger.py). This module wires them and runs the fuse
thread's loop. Rejected messages are counted per reason and the worker keeps serving. The store is the worker's
memory: on restart it resumes from the last checkpoint, and each tile's frame log keeps a frame sent again from being
fused twice.
"""

from __future__ import annotations

import math
import os
import threading
import time
from dataclasses import dataclass

import torch
import zenoh

from parkingtwin.memory import trim_heap
from parkingtwin.params import Params, to_dict
from parkingtwin.tiles.cache import TileCache
from parkingtwin.tiles.committer import Committer, StoreError, error_record
from parkingtwin.tiles.fuser import FrameFuser
from parkingtwin.tiles.grid import TileId, parse_tile_key
from parkingtwin.tiles.store import TileStore

from .baker import BakeHooks, Baker, BakeSchedule
from .checkpoints import Checkpoints
from .durable import Durable
from .inbox import FairInbox, Refusal
from .ingest import Ingest, store_gone
from .keys import Keys
from .ledger import Ledger, WorkerStats
from .messages import FrameLimits, Reason
from .occupancy import OccupancyPublisher
from .ownership import Ownership
from .shards import ReplayBuffer, ShardPolicy, Shards
from .status import StatusSources, status_message
from .trajectories import Trajectories
from .transport import Transport
from .updates import TileUpdates

__all__ = ["Worker", "WorkerOptions", "WorkerStats", "share_cores"]

# every TRIM_EVERY_S glibc's free heap above TRIM_ABOVE_MB goes back to the system (parkingtwin.memory.trim_heap):
# four robots over the whole floor left 1.6 GB free in the threads' arenas (a trim: about 0.15 s)
TRIM_EVERY_S, TRIM_ABOVE_MB = 10.0, 256.0


def share_cores(device: str) -> int:
    """For a worker process on a CPU: half the cores to torch (fusing), the rest to the committer and bake threads.

    With all cores to torch, fusing took 77-100 ms per frame instead of 50 on the 2-core CI machine (demo, 320 x 180).
    Process-wide, so the commands call it, not the class. Returns the thread count before, to restore.
    """
    before = torch.get_num_threads()
    if torch.device(device).type == "cpu":
        torch.set_num_threads(max(1, (os.cpu_count() or 2) // 2))
    return before


@dataclass(frozen=True)
class WorkerOptions:
    """How a worker serves. ``device``: torch's; ``params``: every parameter (the colour configuration baked is
    ``params.fusion.colour_mode``); ``robots``: the robots it takes frames from (None: any); ``occupancy``: judge
    the spaces; ``shard``: ``(i, n)`` or ``"auto"`` (service/shards.py; None: this worker owns every tile);
    ``shard_peers``: the floor's workers by name (None: any owner token counts)."""

    name: str = "worker"
    device: str = "cpu"
    params: Params = Params()
    robots: frozenset[str] | None = None
    occupancy: bool = True
    shard: tuple[int, int] | str | None = None
    shard_peers: frozenset[str] | None = None


class Worker:
    """One floor's worker on an open zenoh ``session`` and a writable ``store``, serving ``site``/``floor`` as
    ``options`` say. Use :meth:`start`, :meth:`run`, :meth:`close` (or the context manager)."""

    def __init__(self, session: zenoh.Session, store: TileStore, site: str, floor: str,
                 options: WorkerOptions = WorkerOptions()) -> None:
        o = self.options = options
        self.session, self.store, self.name, self.params = session, store, o.name, o.params
        name, params = o.name, o.params
        self.keys = keys = Keys(site, floor)
        sp = params.service
        self.ledger = Ledger(sp.max_robots)
        self.inbox = FairInbox(sp.queue, int(sp.queue_mb * 2**20), sp.max_robots, sp.queue_s,
                               lambda robot: self.ledger.dropped(robot, Refusal.QUEUE_LATE.value, time.time()))
        self.updates = TileUpdates(session, store, keys, name, owns=self._owns)
        self.trajectories = Trajectories(sp.trajectory_points, sp.trajectory_step_m, sp.max_robots)
        self.transport = Transport(session, keys, name, self.inbox, self.ledger, FrameLimits(sp.max_pixels,
                                   sp.max_message_bytes), self.updates, self.trajectories)
        self.baker = self.updates.baker = self._baker()
        self.committer = Committer(store, max_pending=4)  # 4 snapshots: ~100 MB
        self.cache = TileCache(store, sp.cache_mb, o.device, committer=self.committer)
        fuser = FrameFuser(store, self.cache, params.dynamic, params.weights, fusion=params.fusion,
                           exposure=params.exposure, registration=params.registration)
        self.ingest = Ingest(store, fuser, keys, self.ledger, self.inbox, self.trajectories, sp, o.robots)
        if o.occupancy:
            self.ingest.occupancy = OccupancyPublisher(session, store, site, floor, params.occupancy)
        self.checkpoints = Checkpoints(store, self.cache, self.committer, self.baker, self.ledger, self.ingest, sp)
        self._hear(Durable())
        self.ownership: Ownership | None = None
        self._occupancy_later = False  # sharded, without range 0: occupancy starts if this worker takes range 0
        self.started = time.time()
        self._closing = threading.Event()  # set by close(): background work stops
        self._busy_since: float | None = None  # when the fuse thread, busy since, last ended a frame (monotonic s)
        self._waited_s = 0.0  # ... and how long it has waited for the bake since

    def _hear(self, durable: Durable) -> None:
        """What the written checkpoints hold, told to the robots (acks) and a sharded worker's peers (its status):
        ``durable`` hears of every frame handled or refused and of every committing checkpoint."""
        self.durable = durable
        self.ingest.on_handled, self.ingest.on_refused = durable.handled, durable.refuse
        self.checkpoints.on_mark = durable.mark

    def _baker(self) -> Baker:
        """The bake thread, reading the fuse thread's states (under their locks) and shedding by the inbox's fill."""
        hooks = BakeHooks(
            on_error=lambda text: self.ledger.reject(Reason.INTERNAL_ERROR, text),
            load=self.inbox.fill,
            live=lambda tile: self.cache.tiles.get(tile),  # the fuse thread's states, read under their locks
            relabel=lambda tile, version: self.cache.relabel(tile, version),  # the inference when the bake is idle
            frames_waiting=lambda: not self.inbox.empty() or bool(self.cache.dirty),  # the frames' rounds first
            newest=lambda tile: self.cache.newest(tile),  # (the cache is made after the bake thread)
        )
        return Baker(self.store, self.updates.published, self.params.fusion.colour_mode,
                     BakeSchedule.of(self.params.service), hooks)

    # -- what the tests and commands read ------------------------------------------------------------------------
    @property
    def stats(self) -> WorkerStats:
        return self.ledger.stats

    @property
    def robots(self) -> dict[str, dict]:
        return self.ledger.robots

    @property
    def pending(self) -> dict:
        return self.ledger.pending

    @property
    def manifest(self) -> dict[str, dict]:
        return self.updates.manifest

    @property
    def session_log(self):
        return self.ingest.session_log

    @property
    def shards(self) -> Shards | None:
        return None if self.ownership is None else self.ownership.shards

    def _owns(self, key: str) -> bool:
        return self.ownership is None or parse_tile_key(key) in self.ownership.shards.tiles

    # -- start ----------------------------------------------------------------------------------------------------
    def start(self) -> Worker:
        self.transport.start(self.status_message, lambda robot: {"worker": self.name, **self.durable.acks(robot)})
        o = self.options
        if o.shard is not None:
            sp = self.params.service
            policy = ShardPolicy(sp.takeover_after_s, peers=o.shard_peers)
            shards = Shards(self.session, self.keys, self.name, self.store.tiles, o.shard, policy, self.store.new_epoch)
            self.ownership = Ownership(shards, ReplayBuffer(int(sp.replay_mb * 2**20)), self.store, self.ingest,
                                       self.checkpoints, self.committer, self.ledger, self._taken)
            self.updates.sharded = True
            self.ownership.hand_off = self.transport.hand_off
            self._hear(self.ownership.durable)  # its ranges, not the whole floor
            self.ownership.start()
            if 0 not in shards.owned and self.ingest.occupancy is not None:  # the owner of range 0 judges the spaces
                self.ingest.occupancy = None
                self._occupancy_later = True
        self.baker.start()
        threading.Thread(target=self.updates.warm_priors, args=(self._closing,), name="priors", daemon=True).start()
        return self

    def _taken(self, r: int, tiles: list[TileId]) -> None:
        """After a takeover of range ``r``: the tiles' manifest entries, and the occupancy with range 0."""
        if r == 0 and self._occupancy_later:
            self.ingest.occupancy = OccupancyPublisher(self.session, self.store, self.keys.site, self.keys.floor,
                                                       self.params.occupancy)
            self._occupancy_later = False
        self.updates.refresh(tiles)

    # -- messages -------------------------------------------------------------------------------------------------
    def manifest_message(self) -> dict:
        return self.updates.message()

    def status_message(self) -> dict:
        return status_message(StatusSources(self.keys, self.name, self.started, self.ledger, self.inbox, self.baker,
                                            self.cache, self.committer, self.transport.answers, self.store_error,
                                            self.shard_status))

    def shard_status(self) -> dict:
        """The status's ``shard`` part ({} when this worker is not sharded), with the bakes of tiles it was fenced off
        that it did not publish (``bakes_withheld``)."""
        if self.ownership is None:
            return {}
        part = self.ownership.status()
        part["shard"]["bakes_withheld"] = self.updates.withheld
        return part

    def store_error(self) -> dict | None:
        """Why the store cannot be written now (path, errno, text, since, failures), from the committer, the bake
        thread or the occupancy's checkpoint; None while it can."""
        got = self.committer.store_error()
        if got is not None:
            return got
        exc = self.baker.error or self.baker.stored.error or self.checkpoints.occupancy_error
        return None if exc is None else error_record(self.store, exc)

    def publish_status(self) -> None:
        self.transport.publish_status()

    # -- the fuse thread ------------------------------------------------------------------------------------------
    def handle(self, received: float, key: str, data: bytes) -> bool:
        """Decode, validate and fuse one message (service/ingest.py). Returns True when it was fused."""
        return self.ingest.handle(received, key, data)

    def checkpoint(self, commit: bool = True) -> list[TileId]:
        """Checkpoint the tiles fused since the last one (service/checkpoints.py); returns those handed to the bake."""
        return self.checkpoints.checkpoint(commit)

    def wait_baked(self, timeout_s: float = 60.0) -> bool:
        """Block until everything fused so far has been checkpointed, committed, baked and published."""
        return self.checkpoints.wait_baked(timeout_s)

    def remove(self, tile: TileId) -> None:
        """Forget a tile's fused colours and publish its tombstone (service/checkpoints.py)."""
        self.checkpoints.remove(tile, self.updates.tombstone)

    def run(self, stop: threading.Event, idle_exit_s: float | None = None) -> None:
        """Serve until ``stop`` is set, or with ``idle_exit_s`` until that long after the last robot left: once a
        robot has come (a frame or its liveliness token), when none is connected, no frame came for that long and
        none is queued. A worker no robot has reached yet waits for one (a robot may start late on a loaded
        machine: an idle clock from the start once ended a worker before its robots had imported torch)."""
        sp = self.params.service
        last_status = last_frame = last_item = last_trim = time.monotonic()
        connected = self.transport.connected
        while not stop.is_set():
            item = self._take(stop)
            while not self.transport.admin.empty():
                self.remove(self.transport.admin.get_nowait())
            now = time.monotonic()
            if item is not None:
                self._fuse(item)
                last_frame = last_item = now
            elif connected is not None and connected.snapshot():
                last_frame = now  # a connected robot that sends nothing yet is not idleness
            self.checkpoints.turn(now, last_item, self.baker.ready)
            if self.ownership is not None:
                self.ownership.round()
            elif self.committer.idle() and not self.checkpoints.committing:
                self.durable.written()
            if now - last_status >= sp.status_every_s:
                self._check_parts()
                self.publish_status()
                last_status = now
            if now - last_trim >= TRIM_EVERY_S:
                trim_heap(TRIM_ABOVE_MB)
                last_trim = now
            if idle_exit_s is not None and now - last_frame > idle_exit_s and self.inbox.empty() \
                    and (self.stats.received or (connected is not None and connected.seen)):
                break

    def _take(self, stop: threading.Event) -> tuple | None:
        """The next frame, or None after 50 ms. A store that cannot be written pauses fusion, and so does a bake
        that has fallen ``[service] bake_lag_s`` behind (counted): frames wait in the inbox meanwhile (bounded in
        frames, bytes and, by ``queue_s``, time; past that they are refused and counted per robot) until the
        committer's retries get through or the bake catches up."""
        held = self.committer.error is not None or self._held(self.params.service.bake_lag_s)
        t0 = time.monotonic()
        if held:
            stop.wait(0.05)
            if self.committer.error is None:
                self.ledger.held(time.monotonic() - t0, time.time())
                self._waited_s += time.monotonic() - t0
            return None
        item = self.inbox.get(0.05)
        if item is None or time.monotonic() - t0 > 0.002:
            self._busy_since, self._waited_s = None, 0.0  # it waited for a frame: the fuse thread was idle
        return item

    def _held(self, lag_s: float) -> bool:
        """Whether the fuse thread waits for the bake: while it bakes, a frame fused has waited ``lag_s`` to be shown
        (0: never waits)."""
        handed = self.baker.oldest_waiting() if lag_s else None
        if handed is None:
            return False
        fused = self.ledger.oldest_pending()
        return time.time() - min(handed, math.inf if fused is None else fused) > lag_s

    def _fuse(self, item: tuple) -> None:
        """Handle one frame (service/ingest.py) and tell the inbox the fuse thread's pace: the time since it last
        ended one while it was busy all along (its checkpoints included, its waits for the bake not), else this
        frame's."""
        t0 = time.monotonic()
        self.ingest.handle_safe(item)
        end = time.monotonic()
        waited, self._waited_s = self._waited_s, 0.0
        self.inbox.took(end - (t0 if self._busy_since is None else self._busy_since) - waited)
        self._busy_since = end

    def _check_parts(self) -> None:
        """RuntimeError when the bake or the committer thread has died (they catch every error of their own; only
        something like SystemExit ends them): a worker that no longer bakes or commits must not look alive."""
        for part, thread in (("bake", self.baker.thread), ("bake store", self.baker.stored.thread),
                             ("committer", self.committer.thread)):
            if not thread.is_alive():
                raise RuntimeError(f"the {part} thread stopped; frames fused since the last checkpoint are in memory "
                                   "only: restart the worker (it resumes from the store)")

    def close(self) -> None:
        """Stop taking frames, fuse those already queued, checkpoint, bake and publish, release the tiles.

        Raises :class:`StoreError` when the store stayed unwritable for ``[service] store_retry_s``: the tiles
        it names keep their last committed state, the frames fused since are lost (and said so)."""
        self._closing.set()
        self.transport.close()
        if self.committer.error is None:
            while (item := self.inbox.get_nowait()) is not None:
                self.ingest.handle_safe(item)
        retry_s = self.params.service.store_retry_s
        self.committer.give_up_s = retry_s  # from here on, an unwritable store ends it
        saved = self.checkpoints.last(retry_s)
        self.baker.close()
        self._close_occupancy()
        if saved and self.committer.drain(retry_s):
            self.durable.settle_all()  # the robots and the peers may forget what was fused
        self.publish_status()
        if saved:
            self.cache.close()  # releases the tiles' locks
        if self.ownership is not None:  # the tiles are written and unlocked: a peer may take them now
            self.ownership.shards.close()
        lost = self.committer.close(timeout_s=0.0 if not saved else None)
        gone = store_gone(self.store)
        if gone is not None:  # one line, and nothing written into what is left of it
            raise StoreError(gone.source, gone.fault, gone.hint).with_lost(lost, self.inbox.qsize())
        if lost or self.checkpoints.occupancy_error is not None:
            exc = self.committer.error or self.checkpoints.occupancy_error
            raise StoreError.of(self.store, exc).with_lost(lost, self.inbox.qsize())
        self.store.root.attrs["worker"] = {"name": self.name, "closed": time.time(), "params": to_dict(self.params)}

    def _close_occupancy(self) -> None:
        if self.ingest.occupancy is not None:
            try:
                self.ingest.occupancy.close()
            except OSError as exc:
                self.checkpoints.occupancy_error = exc

    def __enter__(self) -> Worker:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

"""A worker's status message: its load, counters, queues, bake and checkpoint times, latency, robots and store
health, read from the parts that keep them (the ledger, the inbox, the bake thread, the cache, the query pool)."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import psutil

from parkingtwin.memory import heap_mb
from parkingtwin.tiles.cache import TileCache
from parkingtwin.tiles.committer import Committer

from .answers import Answers
from .baker import Baker
from .inbox import FairInbox
from .keys import Keys
from .ledger import Ledger
from .messages import STATUS_SCHEMA, Load

__all__ = ["StatusSources", "load_state", "memory_part", "status_message"]


@dataclass(frozen=True)
class StatusSources:
    """Where worker ``name``'s status is read from. ``store_error()``: why the store cannot be written (None while it
    can); ``shard()``: the sharded worker's ``{"shard": ...}`` part ({} when not sharded); ``started``: epoch s."""

    keys: Keys
    name: str
    started: float
    ledger: Ledger
    inbox: FairInbox
    baker: Baker
    cache: TileCache
    committer: Committer
    answers: Answers
    store_error: Callable[[], dict | None]
    shard: Callable[[], dict]


def load_state(ledger: Ledger, inbox: FairInbox, shedding: bool, now: float) -> Load:
    """:class:`Load` now: shedding while the bake rounds are held back or a frame was dropped in the last 10 s,
    behind while a robot's queue holds more than a twentieth of its frames or the fuse thread waited for the bake in
    the last 2 s (call under the ledger's lock)."""
    st = ledger.stats
    if shedding or (st.last_drop is not None and now - st.last_drop < 10):
        return Load.SHEDDING
    held = st.last_held is not None and now - st.last_held < 2
    return Load.BEHIND if held or inbox.fill() > 0.05 else Load.NORMAL


def _bake_part(b: Baker) -> dict:
    with b.cv:
        return {"tiles_to_bake": len(b.to_bake), "tiles_published": b.published, "bakes": b.bakes,
                "bake_s": round(b.bake_s, 2), "bake_share": b.shed.share,
                "bake_held_s": round(b.shed.held_s, 2), "bake_shedding": b.shed.shedding,
                "tiles_to_infer": len(b.to_infer), "inferred": b.live.inferred,
                "infer_s": round(b.infer_s, 2), "latency_ms": b.latency.summary()}


def memory_part(s: StatusSources) -> dict[str, float | None]:
    """Where the worker's memory is (MiB): the process's RSS; the tile cache (at most its budget, or one frame's
    tiles); snapshots waiting for the committer; the last bakes kept for incremental ones and the newest GLB of each
    tile (an offer to the bake holds its state weakly: nothing); the inbox; glibc's heap
    (:func:`parkingtwin.memory.heap_mb`)."""
    parts = {"rss": psutil.Process().memory_info().rss, "cache": s.cache.nbytes, "cache_budget": s.cache.budget,
             "committer": s.committer.nbytes, "kept": s.baker.live.nbytes(), "published": s.baker.stored.nbytes(),
             "inbox": s.inbox.total}
    return {k: round(v / 2**20, 1) for k, v in parts.items()} | (heap_mb() or {})


def status_message(s: StatusSources) -> dict:
    """The status message (``STATUS_SCHEMA``) of the worker ``s`` describes."""
    bake, memory = _bake_part(s.baker), memory_part(s)
    store_error, shard = s.store_error(), s.shard()
    with s.ledger.lock:
        st, now = s.ledger.stats, time.time()
        return {"schema": STATUS_SCHEMA, "site": s.keys.site, "floor": s.keys.floor, "worker": s.name,
                "uptime_s": round(now - s.started, 1),
                "state": load_state(s.ledger, s.inbox, s.baker.shed.shedding, now).value,
                "load_average": [round(v, 2) for v in os.getloadavg()],
                "frames_received": st.received, "frames_fused": st.fused,
                "fps": round(s.ledger.fps(now), 2), "first_received": st.first_received, "last_fused": st.last_fused,
                "queue": s.inbox.qsize(), "queue_max": s.inbox.frames_per_robot,
                "queue_mb": round(s.inbox.total / 2**20, 1),
                "drops": dict(st.drops), "rejects": dict(st.rejects), "last_reject": st.last_reject,
                "queries": s.answers.snapshot(), "tiles_dirty": len(s.cache.dirty),
                "tile_frames_replayed": st.tile_frames_replayed, "resends": dict(st.resends), **bake,
                "checkpoint_deferred_s": round(st.checkpoint_deferred_s, 2),
                "checkpoint_s": round(st.checkpoint_s, 2), "fuse_held_s": round(st.fuse_held_s, 2),
                "fuse_ms": round(1000 * st.fuse_s / max(st.fused, 1), 1),
                "decode_ms": round(1000 * st.decode_s / max(st.received, 1), 1),
                "robots": dict(s.ledger.robots), "rss_mb": memory["rss"], "memory_mb": memory,
                "store_error": store_error, "stamp_ns": time.time_ns(), **shard}

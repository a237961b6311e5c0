"""Occupancy in the live service: the worker's tracker, published on change and queryable as a snapshot
(``parkingtwin/<site>/<floor>/occupancy``), kept in the store at every checkpoint so a restart resumes it."""

from __future__ import annotations

import threading
import time

import zenoh

from parkingtwin.occupancy import OccupancyTracker
from parkingtwin.params import OccupancyParams
from parkingtwin.tiles.store import TileStore

from .keys import Keys
from .messages import OCCUPANCY_SCHEMA, FrameMessage, pack

__all__ = ["OccupancyPublisher"]


class OccupancyPublisher:
    def __init__(self, session: zenoh.Session, store: TileStore, site: str, floor: str,
                 params: OccupancyParams = OccupancyParams()) -> None:
        self.session, self.store, self.keys = session, store, Keys(site, floor)
        self.tracker = OccupancyTracker(store.spaces(), params)
        self.tracker.load(*store.read_occupancy())
        self.polygons = {sp["id"]: [[round(x, 3), round(y, 3)] for x, y in sp["polygon"]] for sp in store.spaces()}
        self.lock = threading.Lock()
        self.dirty = False  # observed since the last checkpoint
        self.queryable = session.declare_queryable(self.keys.occupancy, self._on_query)

    def message(self, kind: str, changes: list[dict] | None = None) -> dict:
        with self.lock:
            msg = {"schema": OCCUPANCY_SCHEMA, "site": self.keys.site, "floor": self.keys.floor, "kind": kind,
                   "counts": self.tracker.counts_by_state(), "stamp_ns": time.time_ns()}
            if kind == "snapshot":
                msg["spaces"] = self.tracker.snapshot()
                msg["polygons"] = self.polygons  # world metres, for overlays
            else:
                msg["changes"] = changes or []
            return msg

    def _on_query(self, query: zenoh.Query) -> None:
        query.reply(self.keys.occupancy, pack(self.message("snapshot")))

    def observe(self, msg: FrameMessage, fused: dict) -> list[dict]:
        """Called by the fuse thread with the frame and what :meth:`FrameFuser.fuse` returned."""
        with self.lock:
            changes = self.tracker.observe(fused["K"], fused["T_wc"], fused["depth"], fused["model_depth"],
                                           fused["mask"], msg.stamp_ns, f"{msg.robot}#{msg.seq}")
            self.dirty = True
        if changes:
            self.session.put(self.keys.occupancy, pack(self.message("changes", changes)))
        return changes

    def checkpoint(self) -> None:
        """Keep the occupancy in the store (only when frames were observed since the last time)."""
        with self.lock:
            if not self.dirty:
                return
            snapshot, changes, self.dirty = self.tracker.snapshot(), list(self.tracker.changes), False
        try:
            self.store.write_occupancy(snapshot, changes)
        except OSError:  # a full or read-only store: keep it for the next checkpoint (the committer reports it)
            with self.lock:
                self.dirty = True
            raise

    def close(self) -> None:
        self.checkpoint()
        self.queryable.undeclare()

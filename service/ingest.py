"""The worker's per-frame chain, on its fuse thread: decode a message, validate it against the floor this worker
serves, fuse it into the tiles it sees (the tile cache), and count what happened in the :class:`Ledger`. Nothing here
touches zenoh: a test hands :meth:`Ingest.handle` the bytes a robot would publish."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from parkingtwin.params import ServiceParams
from parkingtwin.tiles.fuser import FrameFuser, FrameKnown
from parkingtwin.tiles.grid import TileId
from parkingtwin.tiles.state import FrameLog
from parkingtwin.tiles.store import StoreGone, TileLocked, TileStore

from .inbox import FairInbox
from .keys import Keys
from .latency import FrameTimes
from .ledger import Ledger
from .messages import FrameLimits, FrameMessage, Reason, Rejected, decode_frame
from .trajectories import Trajectories

__all__ = ["Ingest", "floor_extent", "heading_deg", "store_gone"]

# refusals of what a frame is, told to its robot (sending it again cannot help); a robot key another robot's frame
# came in on, or a robot this worker does not take, tell nothing of that robot's frames
_FOR_GOOD = frozenset(Reason) - {Reason.ROBOT_MISMATCH, Reason.UNKNOWN_ROBOT, Reason.DUPLICATE, Reason.TILE_LOCKED,
                                 Reason.INTERNAL_ERROR, Reason.STORE_UNAVAILABLE}

Item = tuple[float, str, bytes, bool]  # (epoch s received, key, payload, a robot's resend): what the inbox holds


def floor_extent(store: TileStore, margin_m: float) -> np.ndarray:
    """(2, 3) metres: the box a camera may stand in, the floor's tiles and storey with ``margin_m`` around."""
    g, H, m = store.grid, store.geometry.storey_height_m, margin_m
    return np.array([[-m, -m, -m], [g.ni * g.size_m + m, g.nj * g.size_m + m, H + m]])


def heading_deg(T_wc: np.ndarray) -> float:
    """The camera's optical axis on the floor, degrees from +x; ``T_wc``: (4, 4)."""
    return float(np.degrees(np.arctan2(T_wc[1, 2], T_wc[0, 2])))


def store_gone(store: TileStore) -> StoreGone | None:
    """The :class:`StoreGone` error when ``store`` is no longer there, else None."""
    try:
        store.check_present()
    except StoreGone as exc:
        return exc
    return None


class Ingest:
    """Frames in: ``handle`` one message at a time (the fuse thread). ``session_log`` holds the frames fused (or found
    fused) in this run, so a repeat is a duplicate (a tile's reset clears it) unless the robot sent it again because
    it heard of no commit (a resend; counted under ``resends``); ``on_handled(robot, seq)`` hears of each frame
    handled and ``on_refused(robot, seq)`` of each one refused for what it is (service/durable.py). ``allowed``:
    the robots this worker takes (None: any); ``service``: the limits of a message and the margin around the floor a
    camera may stand in. ``tiles`` gives the tiles this worker may write (None: all; sharded: its ranges) and
    ``keep`` keeps a decoded message for a takeover; ``occupancy`` observes each fused frame."""

    def __init__(self, store: TileStore, fuser: FrameFuser, keys: Keys, ledger: Ledger, inbox: FairInbox,
                 trajectories: Trajectories, service: ServiceParams = ServiceParams(),
                 allowed: frozenset[str] | None = None) -> None:
        self.store, self.fuser, self.keys = store, fuser, keys
        self.limits = FrameLimits(service.max_pixels, service.max_message_bytes)
        self.ledger, self.inbox, self.trajectories, self.allowed = ledger, inbox, trajectories, allowed
        self.extent = floor_extent(store, service.map_margin_m)
        self.session_log = FrameLog()
        self.tiles: Callable[[], frozenset[TileId] | None] = lambda: None
        self.keep: Callable[[float, str, FrameMessage, bytes], None] | None = None
        self.on_handled: Callable[[str, int], None] | None = None  # (robot, seq) of each frame handled
        self.on_refused: Callable[[str, int], None] | None = None  # (robot, seq) of each frame refused for good
        self.occupancy = None  # an OccupancyPublisher, where this worker judges the spaces

    def validate(self, key: str, msg: FrameMessage) -> None:
        """Raise :class:`Rejected` for a frame this worker must not fuse (another floor, map or robot's key, a robot
        not allowed, a camera off the floor, a frame fused already)."""
        if (msg.site, msg.floor) != (self.keys.site, self.keys.floor):
            raise Rejected(
                Reason.WRONG_FLOOR, key, f"frame is for {msg.site}/{msg.floor}, this worker serves {self.keys.base}"
            )
        if key.rsplit("/", 1)[-1] != msg.robot:
            raise Rejected(Reason.ROBOT_MISMATCH, key, f"frame of robot {msg.robot!r} published on another robot's key")
        if self.allowed is not None and msg.robot not in self.allowed:
            raise Rejected(Reason.UNKNOWN_ROBOT, key, f"robot {msg.robot!r} is not in this worker's --robots")
        self._validate_map(key, msg)
        c = msg.T_wc[:3, 3]
        if (c < self.extent[0]).any() or (c > self.extent[1]).any():
            raise Rejected(
                Reason.POSE_OUTSIDE_MAP, key, f"camera at {np.round(c, 2).tolist()} m is outside the floor's tiles"
            )
        if (msg.robot, msg.seq) in self.session_log:
            raise Rejected(Reason.DUPLICATE, key, f"frame {msg.robot}#{msg.seq} was fused already")

    def _validate_map(self, key: str, msg: FrameMessage) -> None:
        built = self.store.attrs.get("map", {})
        if msg.map_sha256 and built.get("sha256") and msg.map_sha256 != built["sha256"]:
            raise Rejected(Reason.WRONG_MAP, key, f"frame was recorded on map {msg.map_sha256[:12]}, this store holds "
                           f"{built['sha256'][:12]} ({built.get('source')})")
        if msg.map_level is not None and built.get("level") is not None and msg.map_level != str(built["level"]):
            raise Rejected(
                Reason.WRONG_MAP,
                key,
                f"frame was recorded on level {msg.map_level}, this store holds level {built['level']}",
            )

    def handle(self, received: float, key: str, data: bytes, resend: bool = False) -> bool:
        """Decode, validate and fuse one message (``received``: epoch s; ``resend``: the robot sent it again).
        Returns True when it was fused."""
        started, t0 = time.time(), time.perf_counter()
        msg = None
        try:
            msg = decode_frame(data, self.limits, key)
            # a frame that reached this worker before: no reject (a resend only on its own robot's key)
            own_key = key.rsplit("/", 1)[-1] == msg.robot
            if ((resend and own_key) or self.keys.is_handoff(key)) and (msg.robot, msg.seq) in self.session_log:
                self._known(key, msg)
                return False
            self.validate(key, msg)
        except Rejected as exc:
            self.ledger.reject(exc.reason, str(exc))
            if (msg is not None and exc.reason in _FOR_GOOD and key.rsplit("/", 1)[-1] == msg.robot
                    and self.on_refused is not None):  # (never told of another robot's frames)
                self.on_refused(msg.robot, msg.seq)
            return False
        t1 = time.perf_counter()
        if self.keep is not None:  # kept until every other owner has committed it (a takeover fuses it again)
            self.keep(received, key, msg, data)
        try:
            out = self.fuser.fuse(msg.robot, msg.seq, msg.rgb, msg.depth, msg.K, msg.T_wc,
                                  FrameKnown(msg.exposure_ev, self.tiles()))
        except TileLocked as exc:  # another worker owns a tile this frame sees (one writer per tile)
            self.ledger.reject(Reason.TILE_LOCKED, f"{key}: {exc}")
            return False
        self.session_log.add(msg.robot, msg.seq)
        if self.on_handled is not None:
            self.on_handled(msg.robot, msg.seq)
        if not self._usable(key, msg, out, resend):
            return False
        if self.occupancy is not None:
            self.occupancy.observe(msg, out)
        decode_s, fuse_s = t1 - t0, time.perf_counter() - t1
        T = out["T_wc"]
        yaw = heading_deg(T)
        self.ledger.handled(msg, out, FrameTimes(received, started, time.time()), decode_s, fuse_s, yaw)
        self.trajectories.add(msg.robot[:64], msg.stamp_ns or time.time_ns(), T[0, 3], T[1, 3], yaw)
        return bool(out["fused"]) or not out["elsewhere"]

    def _known(self, key: str, msg: FrameMessage) -> None:
        """A peer's hand-off or a robot's resend of a frame handled here already: counted as known, and handled (in
        the tiles this worker owns now: fused, replayed at a takeover, or loaded from the store)."""
        if self.keys.is_handoff(key):
            self.ledger.handoff("known")
        else:
            self.ledger.resend("known")
        if self.on_handled is not None:
            self.on_handled(msg.robot, msg.seq)

    def _usable(self, key: str, msg: FrameMessage, out: dict, resend: bool) -> bool:
        """False (and a counted reject) for a frame every tile holds already or one without a usable pixel."""
        if out["replayed"]:
            self.ledger.replayed(len(out["replayed"]))
        if out["replayed"] and not out["fused"]:
            if self.keys.is_handoff(key):  # a peer's offer of a frame this worker's tiles took from the store
                self.ledger.handoff("known")
            elif resend:
                self.ledger.resend("known")
            else:
                self.ledger.reject(Reason.DUPLICATE, f"{key}: frame {msg.robot}#{msg.seq} is in the store already")
            return False
        if not out["fused"] and not out["elsewhere"] and out["weight"] <= 0:
            self.ledger.reject(Reason.NO_USABLE_PIXELS, f"{key}: frame {msg.robot}#{msg.seq} has no valid depth on "
                               "the map's surfaces (depth, depth_scale, K or the pose)")
            if self.on_refused is not None:
                self.on_refused(msg.robot, msg.seq)
            return False
        return True

    def handle_safe(self, item: Item) -> None:
        """:meth:`handle`, where a bug counts an ``internal_error`` (or ``store_unavailable``) and the worker goes
        on."""
        try:
            self.handle(*item)
        except Exception as exc:  # a bug must not stop the service: count it, say what it was
            gone = store_gone(self.store)  # (a valid frame whose tiles cannot be read is not a bug of the worker's)
            reason = Reason.INTERNAL_ERROR if gone is None else Reason.STORE_UNAVAILABLE
            self.ledger.reject(reason, f"{item[1]}: {exc.__class__.__name__}: {exc}" if gone is None else str(gone))

    def fuse_again(self, items: list[tuple], tiles: frozenset[TileId], why: str) -> int:
        """Fuse kept messages (``(received, key, robot, seq, data)``) again into ``tiles`` only (a takeover); each
        tile's frame log skips the frames it holds. Returns how many fused into one of them."""
        again = 0
        for received, key, _, _, data in items:
            try:
                started = time.time()
                msg = decode_frame(data, self.limits, key)
                out = self.fuser.fuse(msg.robot, msg.seq, msg.rgb, msg.depth, msg.K, msg.T_wc,
                                      FrameKnown(msg.exposure_ev, tiles))
            except Exception as exc:  # a frame that failed here failed before: counted once, there
                self.ledger.reject(Reason.INTERNAL_ERROR, f"{key}: {why}: {exc.__class__.__name__}: {exc}")
                continue
            again += bool(out["fused"])
            self.ledger.fused_into(out["fused"], FrameTimes(received, started, time.time()))
        return again

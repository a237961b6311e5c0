"""What a worker has counted, under one lock: frames received, fused, dropped and rejected, each robot's last pose,
the fps window, and the frames fused into each tile since its checkpoint (the hand-off from ingest to the
checkpoints). Every part of the worker writes here and the status reads it; nothing here touches zenoh or the store.
"""

from __future__ import annotations

import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field

from parkingtwin.tiles.grid import TileId
from parkingtwin.tiles.shown_exposure import add_evs

from .latency import FrameTimes
from .messages import FrameMessage, Reason

__all__ = ["WorkerStats", "Ledger"]


@dataclass
class WorkerStats:
    received: int = 0
    fused: int = 0
    drops: Counter = field(default_factory=Counter)
    rejects: Counter = field(default_factory=Counter)
    last_reject: str = ""
    tile_frames_replayed: int = 0  # (frame, tile) pairs skipped because the tile holds the frame already
    frames_elsewhere: int = 0  # frames that saw only other workers' tiles (sharded)
    handoffs: Counter = field(default_factory=Counter)  # kept frames offered to a peer that lacked them (sharded):
    # sent, received, known (received but handled here already)
    resends: Counter = field(default_factory=Counter)  # frames a robot sent again: received, known (handled here)
    last_drop: float | None = None  # epoch s of the last frame dropped
    checkpoint_s: float = 0.0
    checkpoint_deferred_s: float = 0.0  # checkpoints due but put off until the bake thread could take them
    fuse_s: float = 0.0
    decode_s: float = 0.0
    fuse_held_s: float = 0.0  # the fuse thread waiting for the bake to catch up ([service] bake_lag_s)
    last_held: float | None = None  # epoch s when it last waited so
    first_received: float | None = None  # epoch seconds
    last_fused: float | None = None


class Ledger:
    """The worker's counters (:class:`WorkerStats`), ``robots`` (name -> its last frame, pose, exposure and
    registration), the fused-frames rate and ``pending`` (tile -> the :class:`FrameTimes` of the frames fused into it
    since its checkpoint). ``max_robots`` bounds the robot entries a sender can make by naming robots."""

    def __init__(self, max_robots: int) -> None:
        self.lock = threading.Lock()
        self.stats = WorkerStats()
        self.robots: dict[str, dict] = {}
        self.rate: deque[tuple[float, int]] = deque(maxlen=32)
        self.pending: dict[TileId, list[FrameTimes]] = {}
        self.max_robots = max_robots
        self.exposures: dict[int, int] = {}  # the estimated exposures fused since the last checkpoint (a histogram)

    def reject(self, reason: Reason | str, text: str) -> None:
        """A refused message, counted under ``reason``; ``text`` (cut to 300 characters) is the last reject shown."""
        with self.lock:
            self.stats.rejects[reason] += 1
            self.stats.last_reject = text[:300]

    def received(self, now: float) -> None:
        with self.lock:
            self.stats.received += 1
            if self.stats.first_received is None:
                self.stats.first_received = now

    def dropped(self, robot: str, refusal: str, now: float) -> None:
        """A frame the inbox refused (``refusal``: its code), counted overall and on the robot's entry."""
        with self.lock:
            self.stats.drops[refusal] += 1
            self.stats.last_drop = now
            name = robot[:64]
            if name in self.robots or len(self.robots) < self.max_robots:  # no growth by made-up names
                r = self.robots.setdefault(name, {"frames": 0})
                r["dropped"] = r.get("dropped", 0) + 1

    def handoff(self, what: str) -> None:
        """A kept frame offered to a peer (``sent``), or one a peer offered (``received``; ``known``: handled here
        already)."""
        with self.lock:
            self.stats.handoffs[what] += 1

    def resend(self, what: str) -> None:
        """A frame a robot sent again, having heard of no commit of it (``received``; ``known``: handled here
        already)."""
        with self.lock:
            self.stats.resends[what] += 1

    def replayed(self, pairs: int) -> None:
        with self.lock:
            self.stats.tile_frames_replayed += pairs

    def handled(self, msg: FrameMessage, out: dict, times: FrameTimes, decode_s: float, fuse_s: float,
                yaw: float) -> None:
        """A handled frame (fused here, or seen only on other workers' tiles) and its robot's pose; ``out`` is
        :meth:`FrameFuser.fuse`'s answer, whose ``T_wc`` (4, 4) is the pose fused at (registered to the map), and
        ``yaw`` its heading in degrees."""
        T = out["T_wc"]
        with self.lock:
            st = self.stats
            if out["fused"] or not out["elsewhere"]:
                st.fused += 1
                st.last_fused = time.time()
                self.rate.append((st.last_fused, st.fused))
            else:
                st.frames_elsewhere += 1  # another worker's tiles only: theirs to count
            st.decode_s += decode_s
            st.fuse_s += fuse_s
            r = self.robots.setdefault(msg.robot, {"frames": 0})
            r.update(frames=r["frames"] + 1, seq=msg.seq, x=round(float(T[0, 3]), 3),
                     y=round(float(T[1, 3]), 3), yaw_deg=round(yaw, 1), stamp_ns=msg.stamp_ns)
            if out["exposure"] is not None:  # the camera's self-calibration (none where the frame gave its exposure)
                r["exposure"] = {k: out["exposure"][k] for k in ("ev", "source", "vignette_corner")}
                if out["fused"]:
                    add_evs(self.exposures, (out["exposure"]["ev"],))
            if out["registration"] is not None:  # how far the odometry was moved to fit the map
                r["registration"] = {k: out["registration"][k] for k in ("outcome", "step_m", "constrained", "sigma_m")}
        self.fused_into(out["fused"], times)

    def fused_into(self, tiles, times: FrameTimes) -> None:
        """A frame fused into ``tiles``: its times wait in ``pending`` for those tiles' checkpoint."""
        with self.lock:
            for t in tiles:
                self.pending.setdefault(t, []).append(times)

    def oldest_pending(self) -> float | None:
        """When the oldest frame fused since its tile's checkpoint was fused (epoch s; None: none waits)."""
        with self.lock:
            return min((frames[0].fused for frames in self.pending.values() if frames), default=None)

    def held(self, seconds: float, now: float) -> None:
        """The fuse thread waited ``seconds`` for the bake (up to ``now``, epoch s)."""
        with self.lock:
            self.stats.fuse_held_s += seconds
            self.stats.last_held = now

    def take_pending(self, tile: TileId) -> list[FrameTimes]:
        """The frames fused into ``tile`` since its last checkpoint (forgotten here: the checkpoint has them)."""
        with self.lock:
            return self.pending.pop(tile, [])

    def fps(self, now: float) -> float:
        """Frames fused per second over the last 10 s (call under :attr:`lock`)."""
        window = [(t, n) for t, n in self.rate if now - t < 10]
        if len(window) < 2:
            return 0.0
        return (window[-1][1] - window[0][1]) / max(window[-1][0] - window[0][0], 1e-9)

"""Where a frame's latency goes: from its arrival at the worker to the publication of a tile update holding it.

Each (frame, tile) pair is timed through the worker's stages (:class:`Stage`): waiting in the inbox, decoding and
fusing, waiting for the next checkpoint of the tile, its bake (reading the tile in memory: commits to the store run
beside, not before) and the publish. The stages of a pair add up to its end-to-end latency. All times are epoch
seconds (``time.time()``).
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass
from enum import Enum

import numpy as np

__all__ = ["Awaiting", "FrameTimes", "LatencyBook", "Stage"]


class Stage(str, Enum):
    """The parts of a frame-to-tile-update latency, in order."""

    QUEUE = "queue"  # arrival -> the fuse thread takes it
    FUSE = "fuse"  # decode, validate, mask and fuse
    CHECKPOINT = "checkpoint"  # fused -> the tile is handed to the bake
    BAKE = "bake"  # handed over -> the bake round starts, resolves, smooths and encodes the tile
    PUBLISH = "publish"  # baked -> the tile update is put on zenoh


@dataclass(frozen=True)
class FrameTimes:
    """One frame's times through the fuse thread: arrival, start and end of its decoding and fusion."""

    received: float
    started: float
    fused: float


class LatencyBook:
    """The newest ``maxlen`` (frame, tile) pairs' stage times (thread-safe)."""

    def __init__(self, maxlen: int = 4096) -> None:
        self.pairs: deque[tuple[float, ...]] = deque(maxlen=maxlen)  # per pair: the seconds of each stage
        self.lock = threading.Lock()

    def add(self, frames: list[FrameTimes], handed: float, baked: float, published: float) -> None:
        """The pairs of ``frames`` whose tile was handed to the bake at ``handed``, baked by ``baked`` and published
        at ``published``."""
        rows = [(f.started - f.received, f.fused - f.started, max(handed - f.fused, 0.0), baked - handed,
                 published - baked) for f in frames]
        with self.lock:
            self.pairs.extend(rows)

    def summary(self) -> dict:
        """``p50``, ``p95``, ``p99`` of the end-to-end latency (ms), ``n``, and per stage its p50 and p95 (ms) and
        mean share of the total."""
        with self.lock:
            a = np.array(self.pairs, dtype=np.float64).reshape(-1, len(Stage))
        if not len(a):
            return {"p50": None, "p95": None, "p99": None, "n": 0, "stages": {}}
        total = a.sum(1)
        ms = lambda v, q: round(float(np.percentile(v, q)) * 1000, 1)  # noqa: E731
        stages = {s.value: {"p50": ms(a[:, k], 50), "p95": ms(a[:, k], 95),
                            "share": round(float(a[:, k].sum() / max(total.sum(), 1e-12)), 3)}
                  for k, s in enumerate(Stage)}
        return {"p50": ms(total, 50), "p95": ms(total, 95), "p99": ms(total, 99), "n": int(len(a)), "stages": stages}


class Awaiting:
    """The frames handed to the bake and not shown yet: per tile, in order, (version, the frames in it, handed at);
    those a publication shows go to :attr:`book`. Not locked: the bake thread's lock guards it."""

    def __init__(self) -> None:
        self.tiles: dict[tuple[int, int], list[tuple[int, list[FrameTimes], float]]] = {}
        self.book = LatencyBook()

    def add(self, tile: tuple[int, int], version: int, frames: list[FrameTimes], handed: float) -> None:
        """``frames`` are in the tile's ``version``, handed to the bake at ``handed`` (epoch s)."""
        self.tiles.setdefault(tile, []).append((version, frames, handed))

    def drop(self, tile: tuple[int, int]) -> None:
        self.tiles.pop(tile, None)

    def shown(self, tile: tuple[int, int], version: int) -> list[tuple[list[FrameTimes], float]]:
        """The tile up to ``version`` is on show: its frames and when they were handed over, forgotten here (for
        :meth:`LatencyBook.add`, outside the lock)."""
        waiting = self.tiles.get(tile, [])
        self.tiles[tile] = [e for e in waiting if e[0] > version]
        return [(frames, handed) for v, frames, handed in waiting if v <= version]

    def framed(self, tile: tuple[int, int]) -> bool:
        """Whether a frame waits for the tile's bake (a tile offered only for its neighbours' frames, the seams
        across the border, waits with none)."""
        return any(frames for _, frames, _ in self.tiles.get(tile, ()))

    def oldest(self) -> float | None:
        """When the oldest frame waiting was fused (epoch s; None: none waits)."""
        return min((frames[0].fused for waiting in self.tiles.values() for _, frames, _ in waiting if frames),
                   default=None)

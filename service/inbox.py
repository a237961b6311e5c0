"""The worker's inbox: one bounded queue per robot, served in turn, so that one sender cannot take another's place.

Bounds, all from ``[service]``: ``queue`` frames per robot; ``queue_mb`` of payloads in all, shared fairly (a robot
within its share of the robots that have frames waiting is always let in, so the inbox holds at most twice
``queue_mb``); ``max_robots`` robots with frames waiting at once; ``queue_s``: a frame is let in only if the fuse
thread will take it within that long, at the pace it takes frames now (robots served in turn: the frames of its
robot before it, times the robots waiting), so that on a machine that falls behind a frame is refused on arrival,
counted, rather than fused a minute late.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from enum import Enum

__all__ = ["FairInbox", "Refusal"]


class Refusal(str, Enum):
    """Why the inbox did not take a frame (the worker counts it under this name)."""

    QUEUE_FULL = "queue_full"
    TOO_MANY_ROBOTS = "too_many_robots"
    QUEUE_LATE = "queue_late"  # the frame would wait more than queue_s to be fused


class FairInbox:
    """Thread-safe: :meth:`put` from zenoh's threads, :meth:`get` from the fuse thread (round robin over robots)."""

    def __init__(self, frames_per_robot: int, max_bytes: int, max_robots: int, max_wait_s: float = 0.0,
                 on_late: Callable[[str], None] | None = None) -> None:
        self.frames_per_robot, self.max_bytes, self.max_robots = frames_per_robot, max_bytes, max_robots
        self.max_wait_s = max_wait_s  # 0: no bound in time
        self.on_late = on_late  # called with the robot of each frame let in that waited past max_wait_s after all
        self.frame_s = 0.0  # the fuse thread's seconds a frame now: the median of the last 32 (took())
        self._took: deque[float] = deque(maxlen=32)
        self.queues: OrderedDict[str, deque] = OrderedDict()  # robots with frames waiting, in serving order
        self.bytes: dict[str, int] = {}
        self.total = 0
        self.cv = threading.Condition()

    def put(self, robot: str, size: int, make: Callable[[], object]) -> Refusal | None:
        """Queue the item ``make()`` returns (``size`` bytes) for ``robot``; returns None, or why it was refused.
        ``make`` runs only when there is room (it copies the payload)."""
        with self.cv:
            q = self.queues.get(robot)
            if q is None and len(self.queues) >= self.max_robots:
                return Refusal.TOO_MANY_ROBOTS
            if q is not None and len(q) >= self.frames_per_robot:
                return Refusal.QUEUE_FULL
            active = len(self.queues) + (q is None)
            if self._timed() and (len(q or ()) + 1) * active * self.frame_s > self.max_wait_s:
                return Refusal.QUEUE_LATE
            mine = self.bytes.get(robot, 0)
            if self.total + size > self.max_bytes and mine + size > self.max_bytes / active:
                return Refusal.QUEUE_FULL
            if q is None:
                q = self.queues[robot] = deque()
            q.append((size, make(), time.monotonic()))
            self.bytes[robot] = mine + size
            self.total += size
            self.cv.notify()
            return None

    def get(self, timeout_s: float) -> object | None:
        """The next robot's oldest frame (robots in turn), or None after ``timeout_s`` without one. A frame that has
        waited past ``max_wait_s`` (the machine slowed after it was let in) is refused now, told to ``on_late``
        (from the 8th frame timed, as on arrival)."""
        late = []
        try:
            with self.cv:
                while True:
                    if not self.queues and not self.cv.wait_for(lambda: bool(self.queues), timeout_s):
                        return None
                    robot, (item, since) = self._pop()
                    if not self._timed() or time.monotonic() - since <= self.max_wait_s:
                        return item
                    late.append(robot)
        finally:
            for robot in late:
                if self.on_late is not None:
                    self.on_late(robot)

    def _timed(self) -> bool:
        """Whether frames are bounded in time now: from the 8th frame timed (the first load tiles and warm torch up,
        seconds each; under the lock)."""
        return bool(self.max_wait_s) and len(self._took) >= 8

    def _pop(self) -> tuple[str, tuple[object, float]]:
        """The next robot's oldest frame and when it was let in (monotonic s), taken out (under the lock)."""
        robot, q = next(iter(self.queues.items()))
        size, item, since = q.popleft()
        self.bytes[robot] -= size
        self.total -= size
        if q:
            self.queues.move_to_end(robot)
        else:
            del self.queues[robot]
            del self.bytes[robot]
        return robot, (item, since)

    def took(self, seconds: float) -> None:
        """The fuse thread took ``seconds`` for a frame (while busy: from the end of the one before, its checkpoints
        included): the median of the last 32 is what a frame's wait is judged by on arrival (a worker's first frames,
        which load tiles and warm torch up, once took seconds each: no mean of them). Its waits for the bake are not
        in it: they come in spells, and as a mean over the few frames let in they once refused every frame, the queue
        empty; a frame let in that then waits too long is refused when taken."""
        with self.cv:
            self._took.append(seconds)
            self.frame_s = sorted(self._took)[len(self._took) // 2]

    def get_nowait(self) -> object | None:
        return self.get(0.0)

    def qsize(self) -> int:
        with self.cv:
            return sum(len(q) for q in self.queues.values())

    def fill(self) -> float:
        """How full the fullest robot's queue is (0..1): the worker's load, for the bake to shed by."""
        with self.cv:
            return max((len(q) for q in self.queues.values()), default=0) / max(self.frames_per_robot, 1)

    def empty(self) -> bool:
        with self.cv:
            return not self.queues

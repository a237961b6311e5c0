"""Which frames a worker's written checkpoints hold, per range of the floor's tiles it owns (an unsharded worker owns
one range, the whole floor): what its peers read in its status before they forget a frame they kept
(service/ownership.py), and what a robot asks before it forgets a frame it sent (service/acks.py).

A frame is handled once it is fused into the worker's tiles (or found there, or seen only on other workers' tiles);
at each committing checkpoint the frames handled so far are marked, and once the committer has written every commit
of that checkpoint the marked ones are settled: a crash after that cannot take them back. A range the worker loses
(fenced off by a newer owner) is settled no more, since its last commits may have been refused. A frame refused for
what it is (another floor, a pose off the map, a corrupt image) is told to its robot as refused: sending it again
cannot help.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from .settled import Settled

__all__ = ["Durable"]

_MAX_ROBOTS = 4096  # robots whose refusals are remembered (a sender naming robots makes no growth past it)


class Durable:
    """The frames handled, marked and settled per owned range. ``owned()``: the ranges the worker owns now;
    ``of()``: how many ranges the floor is cut into. The fuse thread calls every method but :meth:`acks`, which the
    query pool calls."""

    def __init__(self, owned: Callable[[], set[int]] = lambda: {0}, of: Callable[[], int] = lambda: 1) -> None:
        self.owned, self.of = owned, of
        self.handling: dict[int, Settled] = {}  # range -> the frames handled while owning it
        self._marked: dict[int, Settled] = {}  # what the last committing checkpoint's commits hold
        self.settled: dict[int, Settled] = {}  # what the written commits hold (replaced whole, never changed)
        self._refused = Settled()
        self._lock = threading.Lock()  # the refusals, read by the query pool

    def handled(self, robot: str, seq: int) -> None:
        """Frame ``robot``#``seq`` is in every owned range's tiles (or touches none of them)."""
        for r in self.owned():
            self.handling.setdefault(r, Settled()).add(robot, seq)

    def refuse(self, robot: str, seq: int) -> None:
        """Frame ``robot``#``seq`` will never be fused: the robot may forget it."""
        with self._lock:
            if robot in self._refused.runs or len(self._refused.runs) < _MAX_ROBOTS:
                self._refused.add(robot, seq)

    def seed(self, r: int, frames: list[tuple[str, int]]) -> None:
        """Range ``r`` taken over: it holds the ``(robot, seq)`` frames fused again into it."""
        self.handling[r] = held = Settled()
        for robot, seq in frames:
            held.add(robot, seq)

    def mark(self) -> None:
        """At a committing checkpoint: what each owned range will hold once its commits are written."""
        owned = self.owned()
        self._marked = {r: s.copy() for r, s in self.handling.items() if r in owned}

    def written(self) -> None:
        """The committer has written every commit of the last mark (it is idle): the marked frames are settled, in
        the ranges still owned; a range lost meanwhile is forgotten."""
        owned = self.owned()
        for r in [r for r in self.handling if r not in owned]:
            del self.handling[r]
        self.settled = {r: s for r, s in self._marked.items() if r in owned}

    def spoil(self) -> None:
        """A commit of the last mark was dropped (its tile is loaded again): that mark is not to be settled; what
        was settled stays, and the next mark holds the frames fused again."""
        self._marked = self.settled

    def settle_all(self) -> None:
        """Every frame handled is written (the closing checkpoint)."""
        self.mark()
        self.written()

    def acks(self, robot: str) -> dict:
        """What robot ``robot`` may forget: ``of`` (the floor's ranges), ``settled`` (range -> runs of its seqs as
        ``[start0, stop0, ...]``, as in :meth:`Settled.to_wire`) and ``refused`` (runs)."""
        settled = self.settled
        with self._lock:
            refused = self._refused.flat(robot)
        return {"of": self.of(), "settled": {str(r): s.flat(robot) for r, s in settled.items()}, "refused": refused}

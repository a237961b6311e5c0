"""The frames a worker has settled, as runs of sequence numbers per robot: what its peers read in its status to know
which of the frames they keep it still lacks (service/ownership.py).

A high-water mark per robot (the newest seq) cannot say that: a worker cut off from some robots for a while, then
joined again, has a gap below its newest frame, and a peer that pruned by the mark would forget the frames of the gap
that only it received. Runs keep the gap visible. A robot sends its frames in order, so its runs are few; a robot
whose seqs are scattered (a hostile one) is bounded at :data:`MAX_RUNS` runs, its oldest forgotten: a peer then keeps
and offers those frames again, which the receiver finds fused already (never the reverse).
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

__all__ = ["MAX_RUNS", "Settled"]

MAX_RUNS = 256  # runs kept per robot in memory and on the wire
_MAX_ROBOTS = 4096  # robots read from a peer's status (the rest ignored: nothing a peer says is trusted unbounded)


@dataclass
class Settled:
    """``runs``: robot -> sorted, disjoint, non-adjacent ``[start, stop)`` runs of seqs."""

    runs: dict[str, list[list[int]]] = field(default_factory=dict)

    def add(self, robot: str, seq: int) -> None:
        """Settle frame ``robot``#``seq`` (merged into its neighbouring runs)."""
        runs = self.runs.setdefault(robot, [])
        k = bisect.bisect_right(runs, [seq, float("inf")])  # runs[k - 1] starts at or before seq
        if k and runs[k - 1][1] >= seq:  # inside or just past the run before
            if runs[k - 1][1] > seq:
                return
            runs[k - 1][1] = seq + 1
            if k < len(runs) and runs[k][0] == seq + 1:  # it closes the gap to the next run
                runs[k - 1][1] = runs.pop(k)[1]
        elif k < len(runs) and runs[k][0] == seq + 1:
            runs[k][0] = seq
        else:
            runs.insert(k, [seq, seq + 1])
        if len(runs) > MAX_RUNS:
            del runs[0]

    def join(self, other: Settled) -> None:
        """Add every run of ``other`` (merged with these; at most :data:`MAX_RUNS` per robot, the oldest go)."""
        for robot, theirs in other.runs.items():
            merged: list[list[int]] = []
            for a, b in sorted([*self.runs.get(robot, []), *theirs]):
                if merged and a <= merged[-1][1]:
                    merged[-1][1] = max(merged[-1][1], b)
                else:
                    merged.append([a, b])
            self.runs[robot] = merged[-MAX_RUNS:]

    def __contains__(self, key: tuple[str, int]) -> bool:
        runs = self.runs.get(key[0])
        if not runs:
            return False
        k = bisect.bisect_right(runs, [key[1], float("inf")])
        return bool(k) and runs[k - 1][0] <= key[1] < runs[k - 1][1]

    def copy(self) -> Settled:
        return Settled({r: [list(x) for x in runs] for r, runs in self.runs.items()})

    def newest(self) -> dict[str, int]:
        """Robot -> the newest seq settled."""
        return {r: runs[-1][1] - 1 for r, runs in self.runs.items() if runs}

    def flat(self, robot: str) -> list[int]:
        """One robot's runs as ``[start0, stop0, start1, stop1, ...]`` (empty: none)."""
        return [v for run in self.runs.get(robot, []) for v in run]

    def to_wire(self) -> dict[str, list[int]]:
        """Robot -> :meth:`flat` (the status message's form)."""
        return {r: self.flat(r) for r in self.runs}

    @staticmethod
    def from_wire(obj: object) -> Settled:
        """The runs a peer's status gives; ValueError (or TypeError) for anything not of :meth:`to_wire`'s form."""
        if not isinstance(obj, dict) or len(obj) > _MAX_ROBOTS:
            raise ValueError("settled: not a map of robots")
        out = Settled()
        for robot, flat in obj.items():
            if not isinstance(robot, str) or not isinstance(flat, list) or len(flat) % 2 or len(flat) > 2 * MAX_RUNS:
                raise ValueError(f"settled: bad runs for {str(robot)[:40]!r}")
            vals = [int(v) for v in flat]
            runs = [vals[i:i + 2] for i in range(0, len(vals), 2)]
            if any(a >= b for a, b in runs) or any(runs[i][1] >= runs[i + 1][0] for i in range(len(runs) - 1)):
                raise ValueError(f"settled: runs of {robot[:40]!r} not sorted and disjoint")
            out.runs[robot] = runs
        return out

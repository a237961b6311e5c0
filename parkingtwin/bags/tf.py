"""A transform tree over time, as ROS's tf2 keeps it: edges parent -> child, static or sampled at stamps, looked up
between any two frames at a stamp with the samples interpolated (translation linearly, rotation by slerp)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["TransformBuffer", "TransformMissing", "matrix"]


class TransformMissing(LookupError):
    """No transform between two frames at a stamp; ``str()`` says which edge and why."""


def matrix(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(N, 4, 4) rigid transforms from translations t (N, 3) metres and unit quaternions q (N, 4) x y z w."""
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(q).as_matrix()
    T[:, :3, 3] = t
    return T


@dataclass
class _Edge:
    parent: str
    static: bool
    stamps: list[int] = field(default_factory=list)  # ns
    t: list[np.ndarray] = field(default_factory=list)
    q: list[np.ndarray] = field(default_factory=list)
    source: str = "/tf"

    def at(self, stamps: np.ndarray, child: str) -> tuple[np.ndarray, np.ndarray]:
        """(N, 4, 4) parent-from-child at ``stamps`` (N,) ns and (N,) bool: whether the samples cover each stamp."""
        ts, t, q = np.asarray(self.stamps, np.int64), np.asarray(self.t), np.asarray(self.q)
        if self.static:
            return np.repeat(matrix(t[-1:], q[-1:]), len(stamps), 0), np.ones(len(stamps), bool)
        order = np.argsort(ts, kind="stable")
        ts, t, q = ts[order], t[order], q[order]
        ok = (stamps >= ts[0]) & (stamps <= ts[-1])
        k = np.clip(np.searchsorted(ts, stamps, side="right") - 1, 0, max(len(ts) - 2, 0))
        k1 = np.minimum(k + 1, len(ts) - 1)
        span = (ts[k1] - ts[k]).astype(float)
        a = np.where(span > 0, (stamps - ts[k]) / np.where(span > 0, span, 1.0), 0.0).clip(0, 1)
        q0, q1 = q[k], q[k1]
        q1 = np.where((np.sum(q0 * q1, 1) < 0)[:, None], -q1, q1)  # the short way round
        rel = Rotation.from_quat(q0).inv() * Rotation.from_quat(q1)
        rot = Rotation.from_quat(q0) * Rotation.from_rotvec(rel.as_rotvec() * a[:, None])
        T = np.tile(np.eye(4), (len(stamps), 1, 1))
        T[:, :3, :3] = rot.as_matrix()
        T[:, :3, 3] = t[k] + (t[k1] - t[k]) * a[:, None]
        return T, ok


class TransformBuffer:
    """Edges keyed by child frame (a tf tree has one parent per frame). An edge from an odometry topic is preferred to
    the same edge on ``/tf`` (the robot's driver publishes both)."""

    def __init__(self) -> None:
        self.edges: dict[str, _Edge] = {}

    def add(self, parent: str, child: str, stamp_ns: int, t, q, static: bool = False, source: str = "/tf") -> None:
        """One sample of parent-from-child: t (3,) metres, q (4,) x y z w (normalised here; a zero or non-finite one
        raises ValueError)."""
        parent, child = parent.lstrip("/"), child.lstrip("/")
        t, q = np.asarray(t, float), np.asarray(q, float)
        n = np.linalg.norm(q)
        if not (np.isfinite(t).all() and np.isfinite(q).all() and n > 1e-6):
            raise ValueError(f"transform {parent} -> {child} has NaN or a zero quaternion")
        edge = self.edges.get(child)
        if edge is not None and edge.source != source:
            if source == "/tf":
                return  # the odometry topic's samples of this edge win
            edge = None
        if edge is None or edge.parent != parent or edge.static != static:
            edge = self.edges[child] = _Edge(parent, static, source=source)
        if static:
            edge.stamps, edge.t, edge.q = [stamp_ns], [t], [q / n]
        else:
            edge.stamps.append(stamp_ns)
            edge.t.append(t)
            edge.q.append(q / n)

    def prune(self, before_ns: int) -> None:
        """Forget the samples of moving edges older than ``before_ns``, keeping each edge's last two (a live buffer
        stays bounded)."""
        for e in self.edges.values():
            if not e.static and len(e.stamps) > 2:
                keep = max(0, min(len(e.stamps) - 2, sum(1 for t in e.stamps if t < before_ns)))
                if keep:
                    del e.stamps[:keep], e.t[:keep], e.q[:keep]

    def frames(self) -> list[str]:
        return sorted(set(self.edges) | {e.parent for e in self.edges.values()})

    def chain(self, frame: str) -> list[str]:
        """``frame`` and its ancestors up to the root."""
        out = [frame]
        while out[-1] in self.edges and len(out) <= len(self.edges):
            out.append(self.edges[out[-1]].parent)
        return out

    def moves(self, target: str, source: str) -> bool:
        """Whether any edge between the two frames is sampled over time (not static)."""
        up, down = self.chain(source.lstrip("/")), self.chain(target.lstrip("/"))
        between = set(up) ^ set(down)  # the children of the edges below the common ancestor
        return any(not self.edges[f].static for f in between if f in self.edges)

    def root(self, frame: str) -> str:
        return self.chain(frame.lstrip("/"))[-1]

    def lookup(self, target: str, source: str, stamps) -> tuple[np.ndarray, np.ndarray]:
        """(N, 4, 4) target-from-source at ``stamps`` (N,) ns and (N,) bool: every edge on the way covers the stamp.
        Raises :class:`TransformMissing` when the two frames are not connected at all."""
        target, source = target.lstrip("/"), source.lstrip("/")
        stamps = np.atleast_1d(np.asarray(stamps, np.int64))
        up, down = self.chain(source), self.chain(target)
        common = next((f for f in up if f in down), None)
        if common is None:
            raise TransformMissing(f"no transform from {source!r} to {target!r}: {source!r} hangs under "
                                   f"{up[-1]!r} and {target!r} under {down[-1]!r} (frames known: "
                                   f"{', '.join(self.frames()) or 'none'})")
        T = np.tile(np.eye(4), (len(stamps), 1, 1))
        ok = np.ones(len(stamps), bool)
        for chain, invert in ((up, False), (down, True)):
            A = np.tile(np.eye(4), (len(stamps), 1, 1))
            for child in chain[:chain.index(common)]:
                E, covered = self.edges[child].at(stamps, child)
                A, ok = E @ A, ok & covered
            T = np.linalg.inv(A) @ T if invert else A
        return T, ok

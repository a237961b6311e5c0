"""Parking-space occupancy from the frames the twin already fuses: which spaces are taken, and since when.

Each space is probed by points inside it where a parked car's body always is: a grid over the space shrunk by
``inset_m`` (a car is narrower and shorter than its space), at 0.5 m and 0.8 m above the floor (a body spans about
0.3 m to at least 0.85 m). A frame judges the probes it can see, given the static model (no wall or column in front,
within range): a probe is *free* when the observed depth passes beyond it (the ray went through empty space there),
and *taken* when the ray stops at or before it on something standing in the same space, a vehicle by the mask or by
its height above the floor. A ray stopped by anything outside the space (the car next to it) leaves the probe unseen.
A space is observed by the frame when ``min_view_share`` of its probes are seen, and taken when ``occupied_share``
of the seen ones are taken. A change of state needs ``confirm_frames`` agreeing observations in a row; a space never
observed stays ``unknown``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np
import shapely

from .camera import Intrinsics
from .params import OccupancyParams

__all__ = ["SpaceState", "OccupancyTracker", "UNKNOWN", "FREE", "OCCUPIED"]

UNKNOWN, FREE, OCCUPIED = "unknown", "free", "occupied"
_PX = 0.05  # metres per pixel of the space-label raster
PROBE_HEIGHTS_M = (0.5, 0.8)


@dataclass
class SpaceState:
    state: str = UNKNOWN
    confidence: float = 0.0
    last_observed_ns: int | None = None
    last_change_ns: int | None = None
    last_observed_ref: str | None = None  # "robot#seq" of the frame that observed it last
    observations: int = 0
    taken_share: float | None = None  # of the seen samples, in the last observation
    candidate: str | None = None  # a state being confirmed, and how many observations in a row agree with it
    streak: int = 0


class OccupancyTracker:
    """Occupancy of ``spaces`` (dicts with ``id`` and ``polygon`` in world metres, as in the store's plan)."""

    def __init__(self, spaces: list[dict], params: OccupancyParams = OccupancyParams(), spacing_m: float = 0.25,
                 inset_m: float = 0.45, history: bool = False) -> None:
        self.params = params
        self.history: list[tuple[str, list[str]]] | None = [] if history else None  # (ref, spaces observed)
        self.ids = [s["id"] for s in spaces]
        polys = [shapely.Polygon(s["polygon"]) for s in spaces]
        pts, owner = [], []
        for k, p in enumerate(polys):
            core = p.buffer(-inset_m)
            core = core if core.area > 0 else p.buffer(-0.25 * np.sqrt(p.area))
            core = core if core.area > 0 else p
            x0, y0, x1, y1 = core.bounds
            gx, gy = np.meshgrid(
                np.arange(x0 + spacing_m / 2, x1, spacing_m), np.arange(y0 + spacing_m / 2, y1, spacing_m)
            )
            xy = np.column_stack([gx.ravel(), gy.ravel()])
            xy = xy[shapely.contains_xy(core, xy[:, 0], xy[:, 1])] if len(xy) else xy
            if not len(xy):
                xy = np.asarray(core.representative_point().coords)
            xyz = np.concatenate([np.column_stack([xy, np.full(len(xy), h)]) for h in PROBE_HEIGHTS_M])
            pts.append(xyz)
            owner.append(np.full(len(xyz), k))
        self.points = np.concatenate(pts) if pts else np.zeros((0, 3))
        self.owner = np.concatenate(owner) if owner else np.zeros(0, np.int64)
        self.counts = np.bincount(self.owner, minlength=len(polys))
        self.centre = np.array([np.asarray(p.centroid.coords[0]) for p in polys]) if polys else np.zeros((0, 2))
        self.radius = np.array([np.sqrt(p.area) for p in polys]) if polys else np.zeros(0)
        # which space a floor position belongs to (-1: none), to tell a car in this space from one in front of it
        lo = np.min([p.bounds[:2] for p in polys], 0) - 1.0 if polys else np.zeros(2)
        hi = np.max([p.bounds[2:] for p in polys], 0) + 1.0 if polys else np.ones(2)
        self.origin = lo
        shape = tuple(np.ceil((hi - lo) / _PX).astype(int))[::-1]
        label = np.full(shape, -1, np.int32)
        for k, p in enumerate(polys):
            ring = ((np.asarray(p.exterior.coords)[:, :2] - lo) / _PX * 16).round().astype(np.int32)
            cv2.fillPoly(label, [ring], k, cv2.LINE_8, 4)
        self.label = label
        self.spaces = {i: SpaceState() for i in self.ids}
        self.changes: list[dict] = []

    def _space_at(self, xy: np.ndarray) -> np.ndarray:
        c = np.floor((xy - self.origin) / _PX).astype(np.int64)
        h, w = self.label.shape
        ok = (c[:, 0] >= 0) & (c[:, 0] < w) & (c[:, 1] >= 0) & (c[:, 1] < h)
        out = np.full(len(xy), -1, np.int64)
        out[ok] = self.label[c[ok, 1], c[ok, 0]]
        return out

    def judge(self, K: Intrinsics, T_wc: np.ndarray, depth: np.ndarray, model_depth: np.ndarray,
              mask: np.ndarray) -> dict[int, tuple[float, float]]:
        """What one frame says: {space index: (view share, taken share)} for the spaces it observes.

        Args:
            depth, model_depth: (H, W) float32 metres, 0 invalid / no model; mask: (H, W) bool vehicle pixels.
        """
        p = self.params
        cam = T_wc[:3, 3]
        near = np.flatnonzero(np.linalg.norm(self.centre - cam[:2], axis=1) < p.max_range_m + self.radius)
        if not len(near):
            return {}
        sel = np.flatnonzero(np.isin(self.owner, near))
        P = self.points[sel]
        R, t = T_wc[:3, :3], T_wc[:3, 3]
        c = (P - t) @ R  # world -> camera (R^T (P - t)), row vectors
        z = c[:, 2]
        zs = np.maximum(z, 1e-6)
        u = np.round(K.fx * c[:, 0] / zs + K.cx).astype(np.int64)
        v = np.round(K.fy * c[:, 1] / zs + K.cy).astype(np.int64)
        ok = (z > 0.3) & (z < p.max_range_m) & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
        sel, z, u, v = sel[ok], z[ok], u[ok], v[ok]
        dm, d, m = model_depth[v, u], depth[v, u], mask[v, u]
        tol = 0.2 + 0.01 * z
        in_view = (dm <= 0) | (dm > z - tol)  # no wall or column between the camera and the probe
        free = in_view & (d > z + tol)
        rays = np.column_stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones(len(u))])
        hit = (rays * d[:, None]) @ R.T + t  # where the ray stopped
        mine = self._space_at(hit[:, :2]) == self.owner[sel]
        standing = (hit[:, 2] > 0.25) & (hit[:, 2] < 2.6)
        taken = in_view & (d > 0) & (d <= z + tol) & mine & (m | standing)
        n = len(self.ids)
        seen = np.bincount(self.owner[sel], weights=(free | taken), minlength=n)
        tk = np.bincount(self.owner[sel], weights=taken, minlength=n)
        out = {}
        for k in near:
            share = seen[k] / max(self.counts[k], 1)
            if share >= p.min_view_share:
                out[int(k)] = (float(share), float(tk[k] / max(seen[k], 1)))
        return out

    def observe(self, K: Intrinsics, T_wc: np.ndarray, depth: np.ndarray, model_depth: np.ndarray, mask: np.ndarray,
                stamp_ns: int, ref: str = "") -> list[dict]:
        """Update the spaces this frame observes; returns the changes of state it caused."""
        return self.apply(self.judge(K, T_wc, depth, model_depth, mask), stamp_ns, ref)

    def apply(self, judged: dict[int, tuple[float, float]], stamp_ns: int, ref: str = "") -> list[dict]:
        """Update the spaces by one frame's :meth:`judge` (frames in time order: the state machine does not commute,
        so a partitioned run judges in parallel and applies here in order); returns the changes of state."""
        p = self.params
        changes = []
        if self.history is not None:
            self.history.append((ref, [self.ids[k] for k in judged]))
        for k, (view, share) in judged.items():
            s = self.spaces[self.ids[k]]
            s.observations += 1
            s.last_observed_ns, s.last_observed_ref, s.taken_share = int(stamp_ns), ref, round(share, 3)
            say = OCCUPIED if share >= p.occupied_share else FREE
            margin = (share - p.occupied_share) / (1 - p.occupied_share) if say == OCCUPIED else \
                (p.occupied_share - share) / p.occupied_share
            if say == s.state:
                s.candidate, s.streak = None, 0
                s.confidence = round(0.8 * s.confidence + 0.2 * min(1.0, margin * view), 3)
                continue
            s.streak = s.streak + 1 if s.candidate == say else 1
            s.candidate = say
            if s.streak >= p.confirm_frames:
                change = {"space": self.ids[k], "from": s.state, "to": say, "stamp_ns": int(stamp_ns), "ref": ref}
                s.state, s.last_change_ns, s.candidate, s.streak = say, int(stamp_ns), None, 0
                s.confidence = round(min(1.0, margin * view), 3)
                changes.append(change)
        self.changes += changes
        return changes

    def snapshot(self) -> dict[str, dict]:
        return {i: asdict(s) for i, s in self.spaces.items()}

    def load(self, snapshot: dict[str, dict], changes: list[dict] | None = None) -> None:
        """Resume from a :meth:`snapshot` (spaces no longer in the map are dropped)."""
        for i, s in snapshot.items():
            if i in self.spaces:
                self.spaces[i] = SpaceState(**s)
        self.changes = list(changes or [])

    def counts_by_state(self) -> dict[str, int]:
        out = {UNKNOWN: 0, FREE: 0, OCCUPIED: 0}
        for s in self.spaces.values():
            out[s.state] += 1
        return out

"""The simulated garage: the structure the map describes (with optional map error, curbs and pipes it does not),
a ceiling with a lamp grid, and vehicles that park, leave, arrive and drive."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
import shapely

from ..geometry.mesh import boundary_segments, triangulate
from ..osm.floorplan import FloorPlan
from ..shapes import as_multipolygon

__all__ = [
    "Kind",
    "StaticScene",
    "Vehicle",
    "Lamp",
    "build_static_scene",
    "vehicle_mesh",
    "Fleet",
    "place_vehicles",
    "lamp_grid",
]


class Kind(IntEnum):
    """Face kinds of the static scene (stored as int8)."""

    FLOOR = 0
    WALL = 1
    COLUMN = 2
    CEILING = 3
    CURB = 4
    PIPE = 5


@dataclass
class StaticScene:
    """Triangles of the static scene with per-face kind, wall segment (-1 where none) and patch.

    segments: (S, 2, 2) wall segments, free space on the left. patch: (F,) int32, the faces of one planar, convex
    piece (a wall segment's quad, one face of a curb), or the whole floor or ceiling: what
    :func:`parkingtwin.geometry.raycast.strided_cast` interpolates across.
    """

    vertices: np.ndarray
    faces: np.ndarray
    kind: np.ndarray
    segment: np.ndarray
    segments: np.ndarray
    height: float
    free: shapely.MultiPolygon
    patch: np.ndarray


def _box(
    c: np.ndarray, half: np.ndarray, yaw: float, z0: float, z1: float, top_scale: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """A box (optionally with its top face shrunk along x, a windscreen slope) as 8 vertices and 12 outward faces."""
    hx, hy = half
    bottom = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    top = bottom * [top_scale, 0.92 if top_scale < 1 else 1.0]
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    v = np.vstack(
        [np.column_stack([bottom @ R.T + c, np.full(4, z0)]), np.column_stack([top @ R.T + c, np.full(4, z1)])]
    )
    f = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5],
                  [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
    return v, f


def _long_side(poly: shapely.Polygon) -> float:
    c = np.asarray(shapely.minimum_rotated_rectangle(poly).exterior.coords)
    return float(max(np.linalg.norm(c[1] - c[0]), np.linalg.norm(c[2] - c[1]))) if len(c) >= 3 else 0.0


def _column_segments(segs: np.ndarray, solids: list) -> np.ndarray:
    """(S,) bool: the wall segments (S, 2, 2) that belong to a column: the structure behind them is small in both
    directions (a thin inner wall of ICPARK is small in area, not in length)."""
    small = np.zeros(len(segs), bool)
    if not solids:
        return small
    behind = segs.mean(1) + 0.02 * np.column_stack([segs[:, 1, 1] - segs[:, 0, 1], segs[:, 0, 0] - segs[:, 1, 0]]) / \
        np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1, keepdims=True)
    hit = shapely.STRtree(solids).query(shapely.points(behind), predicate="within")
    compact = np.array([_long_side(solids[k]) < 2.0 and solids[k].area < 4.0 for k in range(len(solids))])
    small[hit[0]] = compact[hit[1]]
    return small


def _curbs(a: np.ndarray, b: np.ndarray, small: np.ndarray, rng: np.random.Generator) -> list[tuple]:
    """Curbs and low pipes along a quarter of the long walls (segments a -> b, (S, 2)): (vertices, faces, kind)."""
    long_walls = np.flatnonzero(~small & (np.linalg.norm(b - a, axis=1) > 6.0))
    picked = (rng.choice(long_walls, size=min(len(long_walls), max(1, len(long_walls) // 4)), replace=False)
              if len(long_walls) else [])
    out = []
    for k in picked:
        d = (b[k] - a[k]) / np.linalg.norm(b[k] - a[k])
        normal = np.array([-d[1], d[0]])
        c = (a[k] + b[k]) / 2 + normal * 0.12
        L = np.linalg.norm(b[k] - a[k]) / 2 - 0.3
        yaw = float(np.arctan2(d[1], d[0]))
        if rng.random() < 0.6:  # a curb
            out.append((*_box(c, np.array([L, 0.1]), yaw, 0.0, 0.15), Kind.CURB))
        else:  # a pipe along the wall, below 0.5 m
            out.append((*_box(c, np.array([L, 0.07]), yaw, 0.28, 0.42), Kind.PIPE))
    return out


def build_static_scene(plan: FloorPlan, height: float, rng: np.random.Generator, map_error_m: float = 0.0,
                       curbs: bool = False) -> StaticScene:
    """The structure as the sim renders it: the plan's, each structure shifted by up to ``map_error_m``."""
    solids = list(plan.solid.geoms)
    if map_error_m > 0:
        solids = [shapely.affinity.translate(p, *rng.uniform(-map_error_m, map_error_m, 2)) for p in solids]
    free = as_multipolygon(plan.floor.difference(shapely.union_all(solids))) if solids else plan.floor
    verts, faces, kind, seg, patch = [], [], [], [], []

    def add(v, f, k, s=-1, p=None):
        """p: (F,) patch of each face within this part (None: one patch); made unique across parts."""
        faces.append(f + sum(len(x) for x in verts))
        verts.append(v)
        kind.append(np.full(len(f), k, np.int8))
        seg.append(np.full(len(f), s, np.int64) if np.isscalar(s) else s)
        base = max((int(q.max()) + 1 for q in patch if len(q)), default=0)
        patch.append(base + (np.zeros(len(f), np.int64) if p is None else np.asarray(p, np.int64)))

    v, f = triangulate(free, 0.0, True)
    add(v, f, Kind.FLOOR)
    segs = boundary_segments(free)
    segs = segs[np.linalg.norm(segs[:, 1] - segs[:, 0], axis=1) > 1e-6]
    small = _column_segments(segs, solids)
    n = len(segs)
    a, b = segs[:, 0], segs[:, 1]
    lo, hi = np.zeros(n), np.full(n, height)
    wv = np.stack([np.column_stack([a, lo]), np.column_stack([b, lo]), np.column_stack([b, hi]),
                   np.column_stack([a, hi])], 1).reshape(-1, 3)
    base = (np.arange(n) * 4)[:, None]
    wf = np.concatenate([base + [0, 3, 2], base + [0, 2, 1]])
    add(wv, wf, Kind.WALL, np.concatenate([np.arange(n), np.arange(n)]), np.concatenate([np.arange(n), np.arange(n)]))
    kind[-1][np.concatenate([small, small])] = Kind.COLUMN
    cv, cf = triangulate(plan.floor.buffer(plan.outer_wall_m), height, False)
    add(cv, cf, Kind.CEILING)
    if curbs:
        for v, f, k in _curbs(a, b, small, rng):
            add(v, f, k, p=np.arange(len(f)) // 2)
    return StaticScene(np.concatenate(verts), np.concatenate(faces).astype(np.int32), np.concatenate(kind),
                       np.concatenate(seg), segs, height, free, np.concatenate(patch).astype(np.int32))


@dataclass
class Vehicle:
    """A car-like vehicle. ``track``: (F, 3) x, y, yaw per frame; NaN rows: not in the scene at that frame."""

    id: int
    kind: str  # parked | leaving | arriving | driving
    length: float
    width: float
    height: float
    colour: tuple[float, float, float]  # linear albedo
    track: np.ndarray
    space: str | None = None
    events: list = field(default_factory=list)  # (frame, "left" | "arrived" | ...)

    def to_json(self) -> dict:
        present = ~np.isnan(self.track[:, 0])
        return {"id": self.id, "kind": self.kind, "space": self.space, "length": round(self.length, 3),
                "width": round(self.width, 3), "height": round(self.height, 3),
                "colour": [round(c, 4) for c in self.colour], "present_frames": int(present.sum()),
                "first_frame": int(np.argmax(present)) if present.any() else None, "events": self.events,
                "start": None if not present.any() else np.round(self.track[np.argmax(present)], 3).tolist()}


PART_BODY, PART_CABIN, PART_WHEEL = 0, 1, 2


def vehicle_mesh(v: Vehicle, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """World triangles of a vehicle at a frame: vertices, faces, and (F,) part ids; None when absent."""
    x, y, yaw = v.track[frame]
    if np.isnan(x):
        return None
    return _vehicle_mesh_at(v, np.array([x, y]), float(yaw))


def _vehicle_mesh_at(v: Vehicle, c: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    L, W, H = v.length, v.width, v.height
    body_top = 0.3 + 0.5 * (H - 0.3)
    parts = [(_box(c, np.array([L / 2, W / 2]), yaw, 0.3, body_top), PART_BODY)]
    fwd = np.array([np.cos(yaw), np.sin(yaw)])
    parts.append(
        (_box(c - fwd * 0.08 * L, np.array([0.3 * L, 0.45 * W]), yaw, body_top, H, top_scale=0.72), PART_CABIN)
    )
    side = np.array([-fwd[1], fwd[0]])
    for sx in (-0.32, 0.32):
        for sy in (-1, 1):
            wc = c + fwd * sx * L + side * sy * (W / 2 - 0.14)
            parts.append((_box(wc, np.array([0.33, 0.12]), yaw, 0.0, 0.62), PART_WHEEL))
    verts, faces, part = [], [], []
    for (pv, pf), p in parts:
        faces.append(pf + 8 * len(verts))
        verts.append(pv)
        part.append(np.full(len(pf), p, np.int8))
    return np.concatenate(verts), np.concatenate(faces).astype(np.int32), np.concatenate(part)


class Fleet:
    """Every vehicle's mesh at any frame from one array: each vehicle's mesh is built once in its own frame and moved
    by its track (the same triangles :func:`vehicle_mesh` builds, in one vectorised transform per frame)."""

    def __init__(self, vehicles: list[Vehicle]) -> None:
        self.vehicles = vehicles
        local = [_vehicle_mesh_at(v, np.zeros(2), 0.0) for v in vehicles]
        self.local = np.stack([m[0] for m in local]) if local else np.zeros((0, 48, 3))  # (V, 48, 3)
        self.faces = local[0][1] if local else np.zeros((0, 3), np.int32)  # (72, 3), the same for every vehicle
        self.part = local[0][2] if local else np.zeros(0, np.int8)
        self.track = np.stack([v.track for v in vehicles]) if local else np.zeros((0, 1, 3))  # (V, frames, 3)

    def at(self, frame: int, eye_xy: np.ndarray, reach_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                                      np.ndarray]:
        """The vehicles present at ``frame`` whose centre is within ``reach_m`` of ``eye_xy``: vertices (V*48, 3)
        float32, faces (V*72, 3) uint32, owner (V*72,) vehicle id and part (V*72,) int8 of each face."""
        if not len(self.vehicles):
            return (
                np.zeros((0, 3), np.float32),
                np.zeros((0, 3), np.uint32),
                np.zeros(0, np.int64),
                np.zeros(0, np.int8),
            )
        pos = self.track[:, frame]
        near = np.flatnonzero(
            ~np.isnan(pos[:, 0]) & (np.linalg.norm(np.nan_to_num(pos[:, :2]) - eye_xy, axis=1) < reach_m)
        )
        c, s = np.cos(pos[near, 2]), np.sin(pos[near, 2])
        L = self.local[near]
        x = c[:, None] * L[..., 0] - s[:, None] * L[..., 1] + pos[near, 0, None]
        y = s[:, None] * L[..., 0] + c[:, None] * L[..., 1] + pos[near, 1, None]
        verts = np.stack([x, y, L[..., 2]], -1).reshape(-1, 3).astype(np.float32)
        nv, nf = self.local.shape[1], len(self.faces)
        faces = (self.faces[None] + (np.arange(len(near)) * nv)[:, None, None]).reshape(-1, 3).astype(np.uint32)
        owner = np.repeat(near, nf)
        return verts, faces, owner, np.tile(self.part, len(near))


_COLOURS = [(0.80, 0.80, 0.78), (0.62, 0.63, 0.64), (0.45, 0.46, 0.47), (0.05, 0.05, 0.06), (0.55, 0.06, 0.05),
            (0.06, 0.16, 0.45), (0.72, 0.72, 0.70), (0.30, 0.31, 0.33), (0.62, 0.60, 0.52)]  # white and greys first


def _car(rng: np.random.Generator, vid: int, kind: str, frames: int) -> Vehicle:
    size = rng.random()  # compact .. SUV
    return Vehicle(
        vid,
        kind,
        4.0 + 0.9 * size,
        1.68 + 0.3 * size,
        1.4 + 0.6 * size * rng.uniform(0.6, 1.0),
        _COLOURS[int(rng.integers(len(_COLOURS)))] if rng.random() < 0.85 else tuple(rng.uniform(0.05, 0.7, 3)),
        np.full((frames, 3), np.nan),
    )


def _manoeuvre(v: Vehicle, kind: str, centre: np.ndarray, out_dir: np.ndarray, nearest: int, frames: int,
               rng: np.random.Generator) -> None:
    """A car leaving or arriving: it pulls out (or in) 5-8 s before the camera passes, with a stop halfway, so the
    camera meets the space emptied (or newly taken) and never drives through the car."""
    t0 = int(np.clip(nearest - rng.integers(150, 250), 0, frames - 1))
    steps = 90
    s_prog = np.concatenate([np.linspace(0, 1.5, steps // 3), np.full(steps // 3, 1.5),
                             np.linspace(1.5, 3.0, steps - 2 * (steps // 3))])
    if kind == "arriving":
        s_prog = s_prog[::-1]
    for k, sp in enumerate(s_prog):
        f = t0 + k
        if f < frames:
            v.track[f, :2] = centre + out_dir * sp
    v.events.append((t0, kind))  # the manoeuvre starts: the space is neither free nor taken until it ends
    if kind == "leaving":
        v.track[t0 + steps:] = np.nan
        v.events.append((int(min(t0 + steps, frames - 1)), "left"))
    else:
        v.track[:t0] = np.nan
        v.events.append((int(min(t0 + steps, frames - 1)), "arrived"))


def _space_car(space, route, path: np.ndarray, frames: int, rng: np.random.Generator, moving_share: float,
               vid: int) -> Vehicle | None:
    """A car in ``space`` (parked, leaving or arriving), or None where the space is too short for one."""
    rect = shapely.minimum_rotated_rectangle(space.polygon)
    c = np.asarray(rect.exterior.coords)[:4]
    e1, e2 = c[1] - c[0], c[2] - c[1]
    long_axis = e1 if np.linalg.norm(e1) > np.linalg.norm(e2) else e2
    if np.linalg.norm(long_axis) < 4.2:
        return None
    yaw_s = float(np.arctan2(long_axis[1], long_axis[0])) + (np.pi if rng.random() < 0.5 else 0.0)
    centre = np.asarray(rect.centroid.coords[0])
    u = rng.random()
    kind = "parked" if u > moving_share else ("leaving" if u < moving_share / 2 else "arriving")
    v = _car(rng, vid, kind, frames)
    v.length = min(v.length, float(np.linalg.norm(long_axis)) - 0.3)
    v.space = space.id
    fwd = np.array([np.cos(yaw_s), np.sin(yaw_s)])
    # the space's opening is the short side nearest the route
    nearer = route.distance(shapely.Point(centre + fwd * 3)) < route.distance(shapely.Point(centre - fwd * 3))
    v.track[:] = (*centre, yaw_s)
    if kind != "parked":
        nearest = int(np.argmin(np.linalg.norm(path - centre, axis=1)))
        _manoeuvre(v, kind, centre, fwd if nearer else -fwd, nearest, frames, rng)
    return v


def _lead_car(path: np.ndarray, yaw: np.ndarray, frames: int, rng: np.random.Generator, vid: int) -> Vehicle:
    """An SUV driving ahead of the camera in stop-and-go for 6 s, a quarter into the route."""
    v = _car(rng, vid, "driving", frames)
    v.height, v.width, v.length = 1.95, 1.95, 4.8
    seg = np.arange(frames // 4, min(frames, frames // 4 + 180))
    arc = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    gap = 1.5 + 3.25 * (1 + np.cos(np.linspace(0, 3 * np.pi, len(seg))))  # stop-and-go: 1.5 m .. 8 m to its tail
    for f, g in zip(seg, gap, strict=True):
        k = int(np.searchsorted(arc, arc[f] + g + v.length / 2))
        if k < len(path):  # past the end of the route the car has driven on, out of sight
            v.track[f] = (*path[k], yaw[k])
    return v


NEAR_M = 30.0  # spaces this close to the route get cars (the rest are never seen)


def place_vehicles(plan: FloorPlan, path: np.ndarray, yaw: np.ndarray, frames: int, occupancy: float,
                   rng: np.random.Generator, moving_share: float = 0.15) -> list[Vehicle]:
    """Parked cars in ``occupancy`` of the spaces near the path, some leaving or arriving, and a lead car that drives
    ahead of the camera in stop-and-go (so some frames are mostly vehicle).

    Args:
        path: (F, 2) camera positions; yaw: (F,) headings.
    """
    out: list[Vehicle] = []
    route = shapely.LineString(path) if len(path) > 1 else shapely.Point(path[0])
    for s in plan.spaces:
        if s.polygon.distance(route) > NEAR_M or rng.random() > occupancy:
            continue
        v = _space_car(s, route, path, frames, rng, moving_share, len(out))
        if v is not None:
            out.append(v)
    if frames > 60:
        out.append(_lead_car(path, yaw, frames, rng, len(out)))
    return out


@dataclass(frozen=True)
class Lamp:
    x: float
    y: float
    on: bool


def lamp_grid(plan: FloorPlan, rng: np.random.Generator, spacing: tuple[float, float] = (8.0, 6.0),
              off_share: float = 0.15) -> list[Lamp]:
    """A ceiling lamp grid over the free floor; blocks of lamps are off."""
    x0, y0, x1, y1 = plan.floor.bounds
    xs = np.arange(x0 + spacing[0] / 2, x1, spacing[0])
    ys = np.arange(y0 + spacing[1] / 2, y1, spacing[1])
    X, Y = np.meshgrid(xs, ys)
    X, Y = X.ravel(), Y.ravel()
    inside = shapely.contains_xy(plan.free, X, Y)
    X, Y = X[inside], Y[inside]
    # lamps off in a few rectangular zones
    off = np.zeros(len(X), bool)
    for _ in range(max(1, int(off_share * len(X) / 6))):
        cx, cy = rng.uniform(x0, x1), rng.uniform(y0, y1)
        off |= (np.abs(X - cx) < spacing[0] * 1.2) & (np.abs(Y - cy) < spacing[1] * 1.2)
    return [Lamp(float(x), float(y), not o) for x, y, o in zip(X, Y, off, strict=False)]

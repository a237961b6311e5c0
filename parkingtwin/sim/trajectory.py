"""A robot's route: one way, forward-facing, along the driving lanes at about 5 km/h, the camera about 1.5 m up; or
a recorded trajectory (TUM format) that a real robot drove.

The lanes are found from the map itself: the free floor minus the parking spaces, kept 1.2 m clear of structure, is
skeletonised, and the longest path through the skeleton is the route (any floor plan, generated or read).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import shapely
from scipy.ndimage import uniform_filter1d
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial.transform import Rotation
from skimage.morphology import skeletonize

from ..errors import InputError
from ..geometry.sdf import raster_for, rasterize
from ..osm.floorplan import FloorPlan

__all__ = ["lane_route", "read_tum", "resample"]


def lane_route(plan: FloorPlan, clearance_m: float = 1.2, cell_m: float = 0.25) -> np.ndarray:
    """(N, 2) world metres: the longest path through the skeleton of the drivable floor."""
    spaces = shapely.union_all([s.polygon for s in plan.spaces]) if plan.spaces else shapely.Polygon()
    drivable = plan.free.difference(spaces.buffer(0.3)).buffer(-clearance_m)
    if drivable.is_empty:
        raise InputError(plan.source, "no drivable lane wider than 2.4 m between the parking spaces and the structure")
    r = raster_for(drivable.bounds, cell_m, 2 * cell_m)
    sk = skeletonize(rasterize(drivable, r))
    rows, cols = np.nonzero(sk)
    if len(rows) < 2:
        raise InputError(plan.source, "the drivable floor is too small for a route")
    index = -np.ones(sk.shape, np.int64)
    index[rows, cols] = np.arange(len(rows))
    src, dst, w = [], [], []
    for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
        r2, c2 = rows + dr, cols + dc
        ok = (r2 >= 0) & (r2 < sk.shape[0]) & (c2 >= 0) & (c2 < sk.shape[1])
        j = np.full(len(rows), -1)
        j[ok] = index[r2[ok], c2[ok]]
        keep = j >= 0
        src.append(np.arange(len(rows))[keep])
        dst.append(j[keep])
        w.append(np.full(keep.sum(), np.hypot(dr, dc)))
    g = coo_matrix(
        (np.concatenate(w), (np.concatenate(src), np.concatenate(dst))), shape=(len(rows), len(rows))
    ).tocsr()
    # the largest connected piece, then its diameter by two sweeps: the farthest node from any node, then from that
    _, comp = connected_components(g, directed=False)
    start = int(np.flatnonzero(comp == np.bincount(comp).argmax())[0])
    d0 = dijkstra(g, directed=False, indices=start)
    a = int(np.nanargmax(np.where(np.isfinite(d0), d0, -1)))
    da, pred = dijkstra(g, directed=False, indices=a, return_predecessors=True)
    b = int(np.nanargmax(np.where(np.isfinite(da), da, -1)))
    path = [b]
    while path[-1] != a:
        path.append(pred[path[-1]])
    xy = r.to_world(np.column_stack([cols[path], rows[path]]).astype(float))[::-1]
    return uniform_filter1d(xy, size=9, axis=0, mode="nearest")


def resample(
    route: np.ndarray, step_m: float, frames: int | None = None, turn_smooth_m: float = 2.0
) -> tuple[np.ndarray, np.ndarray]:
    """Points every ``step_m`` along a route and their headings (rad), smoothed over ``turn_smooth_m``.

    Returns:
        xy (F, 2) and yaw (F,); F is ``frames`` when given (the route is cut), else the whole route.
    """
    seg = np.linalg.norm(np.diff(route, axis=0), axis=1)
    arc = np.concatenate([[0], np.cumsum(seg)])
    s = np.arange(0, arc[-1], step_m)
    k = max(3, int(turn_smooth_m / step_m) | 1)
    if frames is not None:  # the headings want a few points past the cut (one frame has a heading too)
        s = s[:max(frames, 1) + k]
    xy = np.column_stack([np.interp(s, arc, route[:, 0]), np.interp(s, arc, route[:, 1])])
    sm = uniform_filter1d(xy, size=k, axis=0, mode="nearest")
    d = np.gradient(sm, axis=0) if len(sm) > 1 else np.array([[1.0, 0.0]])
    yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    n = len(xy) if frames is None else min(frames, len(xy))
    return xy[:n], yaw[:n]


def read_tum(path: str | Path) -> list[np.ndarray]:
    """Camera poses (4, 4) T_wc from a TUM trajectory file: lines ``t tx ty tz qx qy qz qw`` (the camera's optical
    frame in the floor's world frame, metres; ``#`` comments), one frame per line in file order."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot be read as a text file ({exc.__class__.__name__})") from None
    poses = []
    for k, line in enumerate(lines, 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            v = np.array([float(x) for x in line.split()])
        except ValueError:
            v = np.zeros(0)
        if len(v) != 8 or not np.isfinite(v).all() or np.linalg.norm(v[4:]) < 1e-6:
            raise InputError(f"{path}:{k}", "not a TUM pose line (t tx ty tz qx qy qz qw, finite, a non-zero "
                             "quaternion)", "one pose per line, as TUM RGB-D and evo write them")
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(v[4:] / np.linalg.norm(v[4:])).as_matrix()
        T[:3, 3] = v[1:4]
        poses.append(T)
    if len(poses) < 2:
        raise InputError(path, f"{len(poses)} poses: a trajectory needs two at least")
    return poses

"""Coplanar faces merged into as few triangles as their outline needs: the coarse levels of detail of a twin whose
surfaces are planar (floors, ceilings, walls, the tops and bottoms of structure, all extruded from the map).

Faces are grouped by their plane (normal and offset, to a millimetre) and a label (a colour, a texture); each group's
triangles are unioned in the plane, the outline cleared of collinear vertices, parts narrower than ``min_width_m``
dropped (a wall top 0.2 m wide, seen from where a coarse level is drawn, is below its geometric error), and what is
left triangulated again without new vertices (:func:`parkingtwin.geometry.mesh.triangulate`). A straight wall run of
many segments becomes one quad; a tile region's floor, one polygon.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from .mesh import triangulate

__all__ = ["merge_coplanar", "merge_flat", "plane_frames"]

_PLANE_MM = 1e-3  # metres: faces whose planes agree to this are one plane
_GRID_M = 1e-4  # the union's precision (the mesh's own vertex grid)


def plane_frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) unit normals -> (N, 3) u and (N, 3) w, in-plane unit axes with u x w = n; u is horizontal wherever
    the plane is not (along a wall: its length)."""
    steep = np.abs(normals[:, 2]) < 0.9
    ref = np.where(steep[:, None], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0])
    u = np.where(steep[:, None], np.cross(ref, normals), np.cross(normals, ref))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(normals, u)


def _plane_keys(v: np.ndarray, f: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each face's group (plane and label), and each group's unit normal and offset (metres)."""
    t = v[f]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    area2 = np.linalg.norm(n, axis=1)
    n = n / np.maximum(area2, 1e-12)[:, None]
    d = (n * t[:, 0]).sum(1)
    key = np.column_stack([np.round(n * 1000), np.round(d / _PLANE_MM), labels]).astype(np.int64)
    key[area2 < 1e-12] = np.iinfo(np.int64).min  # degenerate faces: a group of their own, dropped
    groups, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    offset = np.bincount(inverse, d, len(groups)) / np.bincount(inverse, minlength=len(groups))
    return inverse, n[first], offset


def _polygonal(geom: BaseGeometry) -> BaseGeometry:
    """The polygons of ``geom`` (an overlay's result may hold lines and points beside them)."""
    parts = shapely.get_parts(geom)
    return shapely.MultiPolygon([q for p in parts if isinstance(p, (shapely.Polygon, shapely.MultiPolygon))
                                 for q in getattr(p, "geoms", [p]) if not q.is_empty])


def _union(tri2: np.ndarray) -> BaseGeometry:
    """The union of (K, 3, 2) triangles on the mesh's grid."""
    return shapely.union_all(shapely.polygons(np.concatenate([tri2, tri2[:, :1]], 1)), grid_size=_GRID_M)


def _cleared(geom: BaseGeometry, min_width_m: float, vertical: bool) -> BaseGeometry:
    """``geom`` with collinear vertices cleared and what is smaller than ``min_width_m`` dropped: of a vertical plane
    the polygons shorter than it (a wall stub, a pillar's side; the plane's first axis is horizontal), of any other
    every part narrower than it (an opening: a wall top goes, the top of a block it runs into stays)."""
    if min_width_m > 0 and not vertical:
        opened = geom.buffer(-min_width_m / 2, join_style="mitre").buffer(min_width_m / 2, join_style="mitre")
        geom = opened.intersection(geom)
    geom = shapely.simplify(geom, _GRID_M, preserve_topology=True)
    parts = [p for p in getattr(geom, "geoms", [geom]) if isinstance(p, shapely.Polygon) and not p.is_empty]
    if vertical:
        parts = [p for p in parts if p.bounds[2] - p.bounds[0] >= min_width_m]
    return shapely.MultiPolygon(parts)


def _lifted(geom: BaseGeometry, u: np.ndarray, w: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``geom`` (in the plane's (u, w) coordinates) triangulated and put back in 3D: (V, 3) and (F, 3) facing
    u x w."""
    pv, pf = triangulate(geom, 0.0, True)
    return pv[:, :1] * u + pv[:, 1:2] * w + origin, pf


def merge_coplanar(vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, min_width_m: float = 0.0
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Coplanar faces of one label merged and re-triangulated; parts narrower than ``min_width_m`` dropped.

    Args:
        vertices: (V, 3) float metres. faces: (F, 3) int. labels: (F,) int, faces of different labels never merge.
        min_width_m: a part of a plane whose width (twice its area over its perimeter) is less is dropped.

    Returns:
        vertices (V', 3) float64, faces (F', 3) int32 facing as the faces they replace, labels (F',) of each face.
    """
    if len(faces) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros(0, labels.dtype)
    v, f = np.asarray(vertices, float), np.asarray(faces)
    group, normal, offset = _plane_keys(v, f, np.asarray(labels))
    u, w = plane_frames(normal)
    order = np.argsort(group, kind="stable")
    cuts = np.flatnonzero(np.diff(group[order])) + 1
    out_v, out_f, out_l, n = [], [], [], 0
    for idx in np.split(order, cuts):
        g = group[idx[0]]
        if not np.isfinite(normal[g]).all() or np.linalg.norm(normal[g]) < 0.5:
            continue
        t = v[f[idx]]
        tri2 = np.stack([t @ u[g], t @ w[g]], -1)
        try:
            pv, pf = _lifted(_cleared(_union(tri2), min_width_m, abs(normal[g][2]) < 0.1), u[g], w[g],
                             offset[g] * normal[g])
        except ValueError:  # an outline Triangle cannot take without new vertices: the faces as they were
            pv, pf = t.reshape(-1, 3), np.arange(3 * len(idx)).reshape(-1, 3)
        if len(pf) == 0:
            continue
        out_v.append(pv)
        out_f.append(pf + n)
        out_l.append(np.full(len(pf), labels[idx[0]]))
        n += len(pv)
    if not out_f:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros(0, labels.dtype)
    return np.concatenate(out_v), np.concatenate(out_f).astype(np.int32), np.concatenate(out_l)



def merge_flat(vertices: np.ndarray, faces: np.ndarray, fill_m: float, clip: BaseGeometry,
               under: BaseGeometry | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A floor's or ceiling's faces merged: horizontal ones per height and facing, each outline closed by
    ``fill_m`` (gaps and holes narrower than it filled: the footprints of walls and pillars a coarse level drops),
    the lowest that faces up joined with ``under`` (the footprints of structure tops the level dropped), and cut to
    ``clip`` (world xy, the node's own squares: nothing spills into a neighbour); others kept.

    Args:
        vertices: (V, 3) float metres, z up. faces: (F, 3) int. fill_m: metres. clip: polygon(s) in world xy.
        under: polygon(s) in world xy, or None.

    Returns:
        vertices (V', 3) float64 and faces (F', 3) int32, facing as the faces they replace.
    """
    v, f = np.asarray(vertices, float), np.asarray(faces)
    t = v[f]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    flat = (np.abs(n[:, 2]) > 0.999 * np.linalg.norm(n, axis=1)) & (np.abs(n[:, 2]) > 1e-12)
    key = np.column_stack([np.round(t[:, 0, 2] / _PLANE_MM), np.sign(n[:, 2])]).astype(np.int64)
    out_v, out_f, k = [t[~flat].reshape(-1, 3)], [np.arange(3 * (~flat).sum()).reshape(-1, 3)], 3 * (~flat).sum()
    groups = np.unique(key[flat], axis=0)
    lowest_up = min((z for z, up in groups if up > 0), default=None)
    for z_mm, up in groups:
        idx = np.flatnonzero(flat & (key[:, 0] == z_mm) & (key[:, 1] == up))
        geom = _union(t[idx][:, :, :2])
        if under is not None and up > 0 and z_mm == lowest_up:
            geom = shapely.union(_polygonal(geom), _polygonal(under), grid_size=_GRID_M)
        if fill_m > 0:  # (a closing holds what it closes; with mitred joins, only joined with it again)
            closed = geom.buffer(fill_m / 2, join_style="mitre").buffer(-fill_m / 2, join_style="mitre")
            geom = shapely.union(_polygonal(closed), _polygonal(geom), grid_size=_GRID_M)
        geom = _cleared(geom.intersection(clip), 0.0, False)
        try:
            pv, pf = triangulate(geom, float(t[idx, 0, 2].mean()), bool(up > 0))
        except ValueError:
            pv, pf = t[idx].reshape(-1, 3), np.arange(3 * len(idx)).reshape(-1, 3)
        out_v.append(pv)
        out_f.append(pf + k)
        k += len(pv)
    return np.concatenate(out_v), np.concatenate(out_f).astype(np.int32)

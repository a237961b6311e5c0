"""The static mesh: the zero level set of the extruded TSDF, cut into tiles that meet without cracks.

For a field extruded along z the level set is the floor (z = 0 over free space), vertical walls along the 2D
contour and the ceiling (z = H over free space, facing down); the tops of the structure at the storey height and a
floor slab (outer faces and bottom) close the structure, so the assembled floor without its ceiling is one watertight
solid. The ceiling is a sheet on top of it, seen from below only (single-sided in the exports, so a view from above
looks through it). Each tile gets the part inside its box: the contour is split where it
crosses a tile edge, and both tiles keep the same split points, so neighbours share their cut edges exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np
import shapely
import triangle
from shapely.geometry import MultiPolygon, box
from shapely.geometry.base import BaseGeometry

from ..shapes import polygon_parts

__all__ = ["Surface", "TileMesh", "triangulate", "triangulate_pslg", "boundary_segments", "border_nodes", "tile_mesh",
           "merge_meshes"]

_SNAP = 1e-9  # metres: clipped coordinates this close to a tile edge are put on it


class Surface(IntEnum):
    """Face labels: which part of the structure a triangle belongs to (stored as uint8)."""

    FLOOR = 0
    WALL = 1
    TOP = 2
    OUTER = 3
    BOTTOM = 4
    CEILING = 5


@dataclass
class TileMesh:
    """A triangle mesh in world metres (z up). Faces are counter-clockwise seen from outside the solid.

    vertices: (V, 3) float64; faces: (F, 3) int32; surface: (F,) uint8 :class:`Surface` labels;
    walls: (W, 2, 2) float64 wall segments at floor level, free space on their left (they carry the wall samples).
    Vertices are not shared between faces of different surfaces, so per-vertex normals are flat per surface.
    """

    vertices: np.ndarray
    faces: np.ndarray
    surface: np.ndarray
    walls: np.ndarray

    @property
    def face_normals(self) -> np.ndarray:
        v = self.vertices[self.faces]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    @property
    def vertex_normals(self) -> np.ndarray:
        """(V, 3) unit normals: the area-weighted mean of the faces around each vertex."""
        v = self.vertices[self.faces]
        n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        acc = np.zeros_like(self.vertices)
        for k in range(3):
            np.add.at(acc, self.faces[:, k], n)
        return acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-12)

    @staticmethod
    def empty() -> "TileMesh":
        return TileMesh(np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros(0, np.uint8), np.zeros((0, 2, 2)))


def triangulate_pslg(vertices: np.ndarray, segments: np.ndarray, seeds: np.ndarray | None = None,
                     seed_labels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Constrained triangulation of a planar straight-line graph over its convex hull, counter-clockwise faces.

    Shewchuk's Triangle (``p``: respect the segments) adds no vertex where segments do not cross, so every edge of
    the graph stays an edge of the mesh. GEOS's constrained Delaunay raised "Unable to find a convex corner" on
    clipped ICPARK tiles, and ear clipping drops collinear vertices, leaving T-junctions; this does neither.

    Args:
        vertices: (V, 2) float64. segments: (S, 2) int vertex indices.
        seeds: (R, 2) points, one inside each face of the graph, and seed_labels: (R,) int labels >= 1 that
            Triangle spreads to every triangle of that face (``A``); triangles in no seeded face get 0.

    Returns:
        faces (F, 3) int32 over the same vertices, and (F,) int8 labels.
    """
    if len(segments) < 3:
        return np.zeros((0, 3), np.int32), np.zeros(0, np.int8)
    data = {"vertices": vertices, "segments": segments}
    opts = "pQ"
    if seeds is not None and len(seeds):
        data["regions"] = np.column_stack([seeds, seed_labels, np.zeros(len(seeds))])
        opts = "pAQ"
    out = triangle.triangulate(data, opts)
    if len(out["vertices"]) != len(vertices):
        raise ValueError("the tile's linework crosses itself: Triangle had to add vertices")
    f = out["triangles"]
    label = (
        out["triangle_attributes"][:, 0].astype(np.int8) if "triangle_attributes" in out else np.zeros(len(f), np.int8)
    )
    t = vertices[f]
    cross = (t[:, 1, 0] - t[:, 0, 0]) * (t[:, 2, 1] - t[:, 0, 1]) - (t[:, 1, 1] - t[:, 0, 1]) * (
        t[:, 2, 0] - t[:, 0, 0]
    )
    keep = cross != 0
    f, label, cw = f[keep].copy(), label[keep], cross[keep] < 0
    f[cw] = f[cw][:, ::-1]
    return f.astype(np.int32), label


def triangulate(geom: BaseGeometry, z: float, up: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Triangulate polygon(s) at height ``z`` without adding vertices (see :func:`triangulate_pslg`).

    Returns:
        vertices (V, 3) float64, faces (F, 3) int32, counter-clockwise seen from +z (``up``) or from -z.
    """
    segs = boundary_segments(geom)
    if len(segs) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int32)
    verts, idx = np.unique(segs.reshape(-1, 2), axis=0, return_inverse=True)
    f, _ = triangulate_pslg(verts, idx.reshape(-1, 2))
    c = verts[f].mean(1)
    f = f[shapely.contains_xy(geom, c[:, 0], c[:, 1])]
    if not up:
        f = f[:, ::-1]
    return np.column_stack([verts, np.full(len(verts), z)]), f


def boundary_segments(geom: BaseGeometry) -> np.ndarray:
    """(N, 2, 2) segments of all rings, oriented so that the polygon's inside is on their left."""
    out = []
    for p in polygon_parts(geom):
        p = shapely.geometry.polygon.orient(p, 1.0)
        for ring in [p.exterior, *p.interiors]:
            c = np.asarray(ring.coords)[:, :2]
            out.append(np.stack([c[:-1], c[1:]], 1))
    return np.concatenate(out) if out else np.zeros((0, 2, 2))


def _quads(segs: np.ndarray, z0: float, z1: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertical quads on segments, facing the segments' left side: 4 vertices and 2 faces each."""
    n = len(segs)
    a, b = segs[:, 0], segs[:, 1]
    v = np.stack([np.column_stack([a, np.full(n, z0)]), np.column_stack([b, np.full(n, z0)]),
                  np.column_stack([b, np.full(n, z1)]), np.column_stack([a, np.full(n, z1)])], 1).reshape(-1, 3)
    base = (np.arange(n) * 4)[:, None]
    # (a0, aH, bH) and (a0, bH, b0) face left of a->b
    f = np.concatenate([base + [0, 3, 2], base + [0, 2, 1]], 0)
    return v, f.astype(np.int32)


def _snap(geom: BaseGeometry, bounds: tuple[float, float, float, float]) -> BaseGeometry:
    def snap(c: np.ndarray) -> np.ndarray:
        for axis, value in ((0, bounds[0]), (0, bounds[2]), (1, bounds[1]), (1, bounds[3])):
            c[np.abs(c[:, axis] - value) <= _SNAP, axis] = value
        return c
    return shapely.transform(geom, snap)


_OUT, _FREE, _SOLID = 0, 1, 2  # region labels; Triangle's unseeded 0 is outside
_BEYOND = 8  # added to the label of a side that lies in the neighbouring tile


def _region(free: BaseGeometry, site: BaseGeometry, xy: np.ndarray) -> np.ndarray:
    """(N,) region labels of points: outside the site, free floor, or structure."""
    in_site = shapely.contains_xy(site, xy[:, 0], xy[:, 1])
    in_free = shapely.contains_xy(free, xy[:, 0], xy[:, 1])
    return np.where(in_free, _FREE, np.where(in_site, _SOLID, _OUT)).astype(np.int8)


def _side_labels(verts: np.ndarray, faces: np.ndarray, label: np.ndarray, segs: np.ndarray,
                 bounds: tuple[float, float, float, float], free: BaseGeometry, site: BaseGeometry,
                 eps: float = 1e-4) -> tuple[np.ndarray, np.ndarray]:
    """Region on the left and on the right of each graph segment, from the triangles on either side.

    A side with no triangle is beyond the tile (then the region is probed just across the tile edge and marked
    ``+ _BEYOND``) or beyond the convex hull (outside the site).
    """
    nv = len(verts)
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    keys = directed[:, 0].astype(np.int64) * nv + directed[:, 1]
    order = np.argsort(keys)
    keys, owner = keys[order], np.tile(label, 3)[order]

    def lookup(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        q = a.astype(np.int64) * nv + b
        pos = np.clip(np.searchsorted(keys, q), 0, max(len(keys) - 1, 0))
        found = (keys[pos] == q) if len(keys) else np.zeros(len(q), bool)
        return np.where(found, owner[pos] if len(keys) else 0, -1)

    left, right = lookup(segs[:, 0], segs[:, 1]), lookup(segs[:, 1], segs[:, 0])
    for side, sign in ((left, 1.0), (right, -1.0)):
        missing = np.flatnonzero(side < 0)
        if not len(missing):
            continue
        a, b = verts[segs[missing, 0]], verts[segs[missing, 1]]
        d = b - a
        normal = sign * np.column_stack([-d[:, 1], d[:, 0]]) / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)[:, None]
        x0, y0, x1, y1 = bounds
        on_border = (((a[:, 0] == x0) & (b[:, 0] == x0)) | ((a[:, 0] == x1) & (b[:, 0] == x1))
                     | ((a[:, 1] == y0) & (b[:, 1] == y0)) | ((a[:, 1] == y1) & (b[:, 1] == y1)))
        probed = _region(free, site, (a + b) / 2 + eps * normal)
        # across a tile edge the neighbour owns that side: mark it, so a face there is built once, by the neighbour
        side[missing] = np.where(on_border, probed + _BEYOND, _OUT)
    return left, right


def border_nodes(vertices: np.ndarray, bounds: tuple[float, float, float, float]) -> np.ndarray:
    """(K, 2) of ``vertices`` (all vertices of the free floor and the site) on the edges of a tile box, put exactly on
    them.

    Where a wall runs along a tile edge, one tile sees the end of its free floor there while its neighbour sees
    uniform structure; both must split the shared edge at that point, or the slab and tops would meet in a T.
    """
    x0, y0, x1, y1 = bounds
    v = vertices[(vertices[:, 0] >= x0 - _SNAP) & (vertices[:, 0] <= x1 + _SNAP)
                 & (vertices[:, 1] >= y0 - _SNAP) & (vertices[:, 1] <= y1 + _SNAP)].copy()
    on = np.zeros(len(v), bool)
    for axis, value in ((0, x0), (0, x1), (1, y0), (1, y1)):
        hit = np.abs(v[:, axis] - value) <= _SNAP
        v[hit, axis] = value
        on |= hit
    return v[on]


def _split_segments(verts: np.ndarray, segs: np.ndarray, nodes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split axis-parallel segments at the ``nodes`` lying inside them (nodes join the vertices)."""
    if not len(nodes):
        return verts, segs
    verts, inverse = np.unique(np.concatenate([verts, nodes]), axis=0, return_inverse=True)
    segs = inverse[segs]
    nodes_idx = inverse[len(inverse) - len(nodes):]
    out = []
    for a, b in segs:
        pa, pb = verts[a], verts[b]
        axis = 0 if pa[0] == pb[0] else 1 if pa[1] == pb[1] else -1
        if axis < 0:
            out.append((a, b))
            continue
        along = 1 - axis
        lo, hi = sorted((pa[along], pb[along]))
        q = verts[nodes_idx]
        inside = nodes_idx[(q[:, axis] == pa[axis]) & (q[:, along] > lo) & (q[:, along] < hi)]
        chain = [a, *sorted(set(inside.tolist()), key=lambda k: abs(verts[k, along] - pa[along])), b]
        out += list(zip(chain[:-1], chain[1:], strict=False))
    return verts, np.asarray(out, dtype=np.int64)


def _planar_graph(lines, nodes: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """The lines' vertices (V, 2) and unique segments (S, 2) of one planar graph, split at ``nodes`` (the tile
    border's cut points) where given."""
    pts = [shapely.get_coordinates(line) for line in lines]
    segs_xy = np.concatenate([np.stack([p[:-1], p[1:]], 1) for p in pts if len(p) >= 2])
    verts, idx = np.unique(segs_xy.reshape(-1, 2), axis=0, return_inverse=True)
    segs = idx.reshape(-1, 2)
    segs = np.unique(np.sort(segs[segs[:, 0] != segs[:, 1]], 1), axis=0)
    if nodes is not None:
        verts, segs = _split_segments(verts, segs, nodes)
    return verts, segs


def _rising(verts: np.ndarray, segs: np.ndarray, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, ...]:
    """The segments (N, 2, 2) walls and outer faces rise on, oriented with their front side (the free floor; the
    site) on the left: a wall or outer face is built by the tile that holds its front side."""
    def oriented(mask_lr: np.ndarray, mask_rl: np.ndarray) -> np.ndarray:
        s = np.concatenate([segs[mask_lr], segs[mask_rl][:, ::-1]])
        return verts[s]

    solid_l, solid_r = np.isin(left, (_SOLID, _SOLID + _BEYOND)), np.isin(right, (_SOLID, _SOLID + _BEYOND))
    out_l, out_r = np.isin(left, (_OUT, _OUT + _BEYOND)), np.isin(right, (_OUT, _OUT + _BEYOND))
    walls = oriented((left == _FREE) & solid_r, (right == _FREE) & solid_l)
    outer = oriented(((left == _FREE) | (left == _SOLID)) & out_r, ((right == _FREE) | (right == _SOLID)) & out_l)
    return walls, outer


def tile_mesh(free: BaseGeometry, site: BaseGeometry, bounds: tuple[float, float, float, float],
              height: float, slab: float, nodes: np.ndarray | None = None, ceiling: bool = True) -> TileMesh:
    """The static mesh inside one tile box.

    The boundaries of the free floor and of the site, clipped to the box, are noded into one planar graph and
    triangulated once; floor, tops and slab bottom are its triangles by region, walls and outer faces rise on its
    segments where the region changes. All surfaces share the graph's vertices, so the tile is crack-free inside,
    and its cut edges are split exactly where its neighbour's are.

    Args:
        free: free floor (world metres), prepared; site: free floor plus the structure and the outer wall band.
        bounds: (x0, y0, x1, y1) of the tile. height: storey height H. slab: slab thickness under z = 0.
        nodes: :func:`border_nodes` of ``free`` and ``site`` for this box. Inputs should be snapped to a fixed
            precision grid (``shapely.set_precision``) so that neighbouring tiles compute the same cut points.
        ceiling: add the ceiling over the free floor (the floor's triangles at ``height``, facing down).
    """
    tile = box(*bounds)
    # clipping can leave lines and points beside the polygons: keep the polygons only
    site_t = MultiPolygon(polygon_parts(_snap(site.intersection(tile), bounds)))
    if site_t.is_empty or site_t.area <= 0:
        return TileMesh.empty()
    free_t = MultiPolygon(polygon_parts(_snap(free.intersection(tile), bounds)))
    lines = shapely.get_parts(shapely.unary_union([site_t.boundary, free_t.boundary]))
    verts, segs = _planar_graph(lines, nodes)
    # one seed point per face of the graph carries its region into the triangles (no test on thin slivers)
    regions = shapely.get_parts(shapely.polygonize(lines))
    seeds = shapely.get_coordinates(shapely.point_on_surface(regions))
    faces, label = triangulate_pslg(verts, segs, seeds, _region(free, site, seeds))
    left, right = _side_labels(verts, faces, label, segs, bounds, free, site)

    walls, outer = _rising(verts, segs, left, right)

    def v3(z: float) -> np.ndarray:
        return np.column_stack([verts, np.full(len(verts), z)])

    parts = [(v3(0.0), faces[label == _FREE], Surface.FLOOR),
             (*_quads(walls, 0.0, height), Surface.WALL),
             (v3(height), faces[label == _SOLID], Surface.TOP),
             (*_quads(outer[:, ::-1], -slab, height), Surface.OUTER),
             (v3(-slab), faces[label != _OUT][:, ::-1], Surface.BOTTOM)]
    if ceiling:
        parts.append((v3(height), faces[label == _FREE][:, ::-1], Surface.CEILING))
    m = merge_meshes([_compact(TileMesh(v, f, np.full(len(f), s, np.uint8), np.zeros((0, 2, 2)))) for v, f, s in parts])
    m.walls = walls
    return m


def _compact(m: TileMesh) -> TileMesh:
    """Drop vertices no face uses."""
    used, inverse = np.unique(m.faces, return_inverse=True)
    return TileMesh(m.vertices[used], inverse.reshape(-1, 3).astype(np.int32), m.surface, m.walls)


def merge_meshes(meshes: list[TileMesh]) -> TileMesh:
    """Concatenate meshes (no vertex welding)."""
    meshes = [m for m in meshes if len(m.faces)]
    if not meshes:
        return TileMesh.empty()
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return TileMesh(np.concatenate([m.vertices for m in meshes]),
                    np.concatenate([m.faces + o for m, o in zip(meshes, offsets, strict=False)]).astype(np.int32),
                    np.concatenate([m.surface for m in meshes]),
                    np.concatenate([m.walls for m in meshes]))

"""Depth of the static model D_M at any pose: Open3D ray casting of the tile meshes (BVH, C++, all cores).

The model is a few large planar faces, so ``render`` casts one ray in ``stride`` x ``stride`` pixels and gives every
pixel whose four surrounding cast rays hit one *patch* the exact depth of its plane; only the pixels where the patch
changes are cast. A patch is the faces of one tile that share a plane and a texel addressing: one wall segment's quad
(convex: a ray between four rays that meet it meets it too), or a tile's floor, whose triangulation's inner edges then
cost no casts (half the casts at 640 x 360). Against casting every ray the face's patch differs only where something
thinner than ``stride`` pixels falls between cast rays (``benchmarks/bench_fusion.py`` measures it).
:func:`strided_cast` is that scheme for any scene of planar patches (the sim renders its garage with it too).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable

import numpy as np
import open3d as o3d

from ..camera import Intrinsics, camera_rays, ray_directions
from .mesh import Surface, TileMesh

__all__ = [
    "StaticRaycaster",
    "StridedHits",
    "strided_cast",
    "uniform_pixels",
    "face_planes",
    "grid_weights",
    "grid_coordinates",
    "open3d_caster",
    "Caster",
]

_STRIP_PX = 40_000  # pixels evaluated at a time: their temporaries stay in the core's cache

# cast(origin (3,), directions (M, 3)) -> t (M,) float32 (inf where none), face (M,) int32 (-1 where none)
Caster = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


@functools.lru_cache(maxsize=8)
def _pixel_grid(W: int, H: int) -> tuple[np.ndarray, np.ndarray]:
    """(H*W,) float32 pixel columns and rows."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    return u.reshape(-1), v.reshape(-1)


def _grid_lines(n: int, stride: int) -> np.ndarray:
    """Cast rows (or columns) 0, s, 2s, ... and the last one."""
    return np.unique(np.minimum(np.arange(0, n + stride - 1, stride), n - 1))


@functools.lru_cache(maxsize=8)
def grid_coordinates(W: int, H: int, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Where every pixel lies on the cast grid: (H, W) float32 grid column and row (cell index plus fraction)."""

    def axis(n: int) -> np.ndarray:
        lines = _grid_lines(n, stride)
        x = np.arange(n)
        c = np.minimum(x // stride, max(len(lines) - 2, 0))
        span = np.maximum(lines[np.minimum(c + 1, len(lines) - 1)] - lines[c], 1)
        return (c + np.clip((x - lines[c]) / span, 0, 1)).astype(np.float32)

    gu, gv = np.broadcast_to(axis(W)[None, :], (H, W)), np.broadcast_to(axis(H)[:, None], (H, W))
    return np.ascontiguousarray(gu), np.ascontiguousarray(gv)


@functools.lru_cache(maxsize=8)
def grid_weights(W: int, H: int, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear interpolation from the cast grid to every pixel: corner grid indices (4, H*W) intp and weights
    (4, H*W) float32 (top-left, top-right, bottom-left, bottom-right of the pixel's cell)."""
    gw, gh = len(_grid_lines(W, stride)), len(_grid_lines(H, stride))
    gu, gv = (g.reshape(-1) for g in grid_coordinates(W, H, stride))
    cu, cv = np.floor(gu).astype(np.intp), np.floor(gv).astype(np.intp)
    cu, cv = np.minimum(cu, max(gw - 2, 0)), np.minimum(cv, max(gh - 2, 0))
    a, b = gu - cu, gv - cv
    c1, r1 = np.minimum(cu + 1, gw - 1), np.minimum(cv + 1, gh - 1)
    idx = np.stack([cv * gw + cu, cv * gw + c1, r1 * gw + cu, r1 * gw + c1])
    w = np.stack([(1 - a) * (1 - b), a * (1 - b), (1 - a) * b, a * b]).astype(np.float32)
    idx.flags.writeable = w.flags.writeable = False
    return idx, w


def face_planes(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 4) float32 unit normal n and offset c of each face's plane n . x = c (counter-clockwise faces)."""
    tri = vertices[faces.astype(np.int64)].astype(np.float64)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return np.concatenate([n, np.einsum("ij,ij->i", n, tri[:, 0])[:, None]], 1).astype(np.float32)


def open3d_caster(scene: o3d.t.geometry.RaycastingScene, threads: int = 0) -> Caster:
    """A :data:`Caster` over an Open3D scene (``threads`` 0: all cores)."""

    def cast(o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rays = np.empty((len(d), 6), np.float32)
        rays[:, :3], rays[:, 3:] = o, d
        hit = scene.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=threads)
        t = hit["t_hit"].numpy()
        face = hit["primitive_ids"].numpy().astype(np.int32)
        face[~np.isfinite(t)] = -1
        return t, face

    return cast


@dataclass(frozen=True)
class StridedHits:
    """What every pixel's ray meets: ``t`` (H*W,) float32 z-depth (inf: nothing), ``face`` (H*W,) int32 (-1);
    ``uniform`` (H*W,) bool: the pixel lies in a cell whose four cast rays met one patch (its values may be
    interpolated from the cell's corners, :func:`grid_weights`); ``grid`` (gh*gw,) the pixels of the cast grid,
    ``grid_shape`` (gh, gw); ``shape`` (H, W)."""

    t: np.ndarray
    face: np.ndarray
    uniform: np.ndarray
    grid: np.ndarray
    grid_shape: tuple[int, int]
    shape: tuple[int, int]


def uniform_pixels(patch: np.ndarray, stride: int, H: int, W: int) -> np.ndarray:
    """(H*W,) bool: the pixels whose cell's four corners on the cast grid have one patch (``patch`` (gh, gw))."""
    same = np.zeros(patch.shape, bool)
    same[:-1, :-1] = ((patch[:-1, :-1] == patch[:-1, 1:]) & (patch[:-1, :-1] == patch[1:, :-1])
                      & (patch[:-1, :-1] == patch[1:, 1:]))
    return np.repeat(np.repeat(same, stride, 0), stride, 1)[:H, :W].reshape(-1)


def _inverse_depth_planes(plane: np.ndarray, fc: np.ndarray, K: Intrinsics,
                          T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """On a plane n . x = c, 1 / z is affine in the pixel: A u + B v + C, per face met on the grid ``fc`` (a uniform
    cell's pixels take its top-left corner's face), not per face of the lot. Returns (3, M + 1) float32 (A, B, C;
    row 0 is no face, 1 / z = 0) and the table row of each grid cell (fc's shape) int32."""
    met, idx = np.unique(fc, return_inverse=True)
    pl = plane[met[met >= 0]].astype(np.float64)
    m = pl[:, :3] @ T_wc[:3, :3]
    k = pl[:, 3] - pl[:, :3] @ T_wc[:3, 3]
    k = np.where(np.abs(k) < 1e-9, np.inf, k)  # the camera on the plane: no depth from it
    abc = np.zeros((3, len(k) + 1), np.float32)
    abc[:, 1:] = np.stack([m[:, 0] / K.fx, m[:, 1] / K.fy, m[:, 2] - m[:, 0] * K.cx / K.fx - m[:, 1] * K.cy / K.fy]) / k
    return abc, (idx.reshape(fc.shape) + (0 if met[0] < 0 else 1)).astype(np.int32)


def _plane_depths(abc: np.ndarray, row_px: np.ndarray, same: np.ndarray, face: np.ndarray, H: int,
                  W: int) -> np.ndarray:
    """(H W,) float32 z-depth of the uniform pixels from their planes (inf elsewhere), by strips of rows (their
    temporaries stay in cache), and only where a plane is met: a scene of a few objects (the sim's vehicles)
    misses most pixels."""
    u, v = _pixel_grid(W, H)
    t = np.full(H * W, np.inf, np.float32)
    step = max(1, _STRIP_PX // W) * W
    for a in range(0, H * W, step):
        sl = slice(a, min(a + step, H * W))
        on = np.flatnonzero(same[sl] & (face[sl] >= 0))
        if 2 * len(on) > sl.stop - sl.start:  # most pixels: whole rows are cheaper than gathering them
            f1 = row_px[sl]
            with np.errstate(divide="ignore"):
                ts = 1.0 / (np.take(abc[0], f1) * u[sl] + np.take(abc[1], f1) * v[sl] + np.take(abc[2], f1))
            t[sl] = np.where(same[sl] & (f1 > 0), ts, np.float32(np.inf))
        elif len(on):
            f1 = np.take(row_px[sl], on)
            with np.errstate(divide="ignore"):
                t[a + on] = 1.0 / (np.take(abc[0], f1) * np.take(u[sl], on) + np.take(abc[1], f1) * np.take(v[sl], on)
                                   + np.take(abc[2], f1))
    return t


def strided_cast(cast: Caster, plane: np.ndarray, patch1: np.ndarray, K: Intrinsics, T_wc: np.ndarray,
                 stride: int, roi: np.ndarray | None = None) -> StridedHits:
    """Cast every pixel of camera ``K`` at ``T_wc`` through ``cast`` by the patch scheme of the module.

    Args:
        plane: (F, 4) float32 face planes (:func:`face_planes`); patch1: (F + 1,) int32 patch of face - 1 (entry 0:
            no hit, -1). ``stride`` 1 casts every ray. roi: (H*W,) bool, the pixels whose rays can meet anything
            (None: all); the others miss without being cast.
    """
    o, H, W = T_wc[:3, 3].astype(np.float32), K.height, K.width
    if stride <= 1:
        t, face = cast(o, ray_directions(K, T_wc))
        return StridedHits(t, face, np.zeros(H * W, bool), np.arange(H * W), (H, W), (H, W))
    rays, R = camera_rays(K), T_wc[:3, :3].T.astype(np.float32)

    def cast_px(px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # only the rays cast, only within the roi
        if roi is None:
            return cast(o, np.take(rays, px, axis=0) @ R)
        t, face = np.full(len(px), np.inf, np.float32), np.full(len(px), -1, np.int32)
        sel = np.flatnonzero(np.take(roi, px))
        if len(sel):
            t[sel], face[sel] = cast(o, np.take(rays, np.take(px, sel), axis=0) @ R)
        return t, face

    us, vs = _grid_lines(W, stride), _grid_lines(H, stride)
    grid = (vs[:, None] * W + us[None, :]).reshape(-1)
    fc = cast_px(grid)[1].reshape(len(vs), len(us))
    same = uniform_pixels(np.take(patch1, fc + 1), stride, H, W)
    face = np.repeat(np.repeat(fc, stride, 0), stride, 1)[:H, :W].reshape(-1)
    abc, row = _inverse_depth_planes(plane, fc, K, T_wc)
    row_px = np.repeat(np.repeat(row, stride, 0), stride, 1)[:H, :W].reshape(-1)
    t = _plane_depths(abc, row_px, same, face, H, W)
    changed = np.flatnonzero(~same)
    t[changed], face[changed] = cast_px(changed)
    return StridedHits(t, face, same, grid, fc.shape, (H, W))


def _wall_segments(m: TileMesh) -> np.ndarray:
    """(F,) the wall segment of each face of a tile mesh (-1 for other surfaces).

    ``tile_mesh`` builds a quad per wall segment, in segment order: the tile's wall faces are first the (a0, aH, bH)
    triangle of every segment, then the (a0, bH, b0) triangle of every segment.
    """
    out = np.full(len(m.faces), -1, np.int64)
    wall = np.flatnonzero(m.surface == Surface.WALL)
    W = len(m.walls)
    if W == 0 or len(wall) != 2 * W:
        return out
    seg = np.arange(len(wall)) % W
    a0 = m.vertices[m.faces[wall, 0], :2]
    if not np.allclose(a0, m.walls[seg, 0], atol=1e-6):
        raise ValueError("the tile mesh's wall faces are not in wall-segment order")
    out[wall] = seg
    return out


class StaticRaycaster:
    """Casts camera rays against the static mesh.

    Face ids index the concatenation of the meshes given; ``face_tile``, ``face_surface`` and ``face_segment`` say
    which tile (index into ``keys``), surface and wall segment of its tile a face belongs to; ``face_patch`` groups
    the faces of one tile, surface, segment and plane.
    """

    def __init__(self, meshes: dict[tuple[int, int], TileMesh]) -> None:
        keys = sorted(meshes)
        self.keys = keys
        verts, faces, tile, surface, segment = [], [], [], [], []
        base = 0
        for k, key in enumerate(keys):
            m = meshes[key]
            verts.append(m.vertices.astype(np.float32))
            faces.append(m.faces + base)
            tile.append(np.full(len(m.faces), k, np.int32))
            surface.append(m.surface)
            segment.append(_wall_segments(m))
            base += len(m.vertices)
        self.vertices = np.concatenate(verts)
        self.faces = np.concatenate(faces).astype(np.uint32)
        self.face_tile = np.concatenate(tile)
        self.face_surface = np.concatenate(surface)
        self.face_segment = np.concatenate(segment)
        self.face_plane = face_planes(self.vertices, self.faces)
        key = np.concatenate([np.stack([self.face_tile, self.face_surface, self.face_segment], 1).astype(np.int64),
                              np.round(self.face_plane.astype(np.float64) * 1e4).astype(np.int64)], 1)
        self.face_patch = np.unique(key, axis=0, return_inverse=True)[1].reshape(-1).astype(np.int32)
        self._patch1 = np.r_[-1, self.face_patch].astype(np.int32)  # by face + 1: face -1 (no hit) is patch -1
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.faces))
        self._cast = open3d_caster(self.scene)

    def render(self, K: Intrinsics, T_wc: np.ndarray, stride: int = 1) -> dict[str, np.ndarray]:
        """z-depth (H, W) float32 metres (0 where no surface) and face ids (H, W) int32 (-1; ``face_plane`` has
        their planes).

        ``stride`` 1 casts every pixel's ray; larger strides cast the patch changes only (see the module); a pixel
        of a cell gets the face its top-left cast ray hit, which is on the same patch.
        """
        h = strided_cast(self._cast, self.face_plane, self._patch1, K, T_wc, stride)
        H, W = h.shape
        return {"depth": np.where(h.face >= 0, h.t, np.float32(0)).reshape(H, W), "face": h.face.reshape(H, W),
                "eye": T_wc[:3, 3].astype(np.float32)}

"""Depth of the static model D_M at any pose: Open3D ray casting of the tile meshes (BVH, C++, all cores).

The model is a few large planar faces, so ``render`` casts one ray in ``stride`` x ``stride`` pixels and gives every
pixel whose four surrounding cast rays hit one *patch* the exact depth of its plane; only the pixels where the patch
changes are cast. A patch is the faces of one tile that share a plane and a texel addressing: one wall segment's quad
(convex: a ray between four rays that meet it meets it too), or a tile's floor, whose triangulation's inner edges then
cost no casts (half the casts at 640 x 360). Against casting every ray the face's patch differs only where something
thinner than ``stride`` pixels falls between cast rays (``benchmarks/bench_fusion.py`` measures it).
"""

from __future__ import annotations

import functools

import numpy as np
import open3d as o3d

from ..camera import Intrinsics, camera_rays, ray_directions
from .mesh import Surface, TileMesh

__all__ = ["StaticRaycaster"]


@functools.lru_cache(maxsize=8)
def _pixel_grid(W: int, H: int) -> tuple[np.ndarray, np.ndarray]:
    """(H*W,) float32 pixel columns and rows."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    return u.reshape(-1), v.reshape(-1)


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
        tri = self.vertices[self.faces.astype(np.int64)].astype(np.float64)
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        self.face_plane = np.concatenate([n, np.einsum("ij,ij->i", n, tri[:, 0])[:, None]], 1).astype(np.float32)
        key = np.concatenate([np.stack([self.face_tile, self.face_surface, self.face_segment], 1).astype(np.int64),
                              np.round(self.face_plane.astype(np.float64) * 1e4).astype(np.int64)], 1)
        self.face_patch = np.unique(key, axis=0, return_inverse=True)[1].reshape(-1).astype(np.int32)
        self._patch1 = np.r_[-1, self.face_patch].astype(np.int32)  # by face + 1: face -1 (no hit) is patch -1
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.faces))

    def _cast(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N,) t along the rays from ``o`` (3,) along ``d`` (N, 3) (inf where none) and face ids (-1)."""
        rays = np.empty((len(d), 6), np.float32)
        rays[:, :3], rays[:, 3:] = o, d
        hit = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
        t = hit["t_hit"].numpy()
        face = hit["primitive_ids"].numpy().astype(np.int32)
        face[~np.isfinite(t)] = -1
        return t, face

    def render(self, K: Intrinsics, T_wc: np.ndarray, stride: int = 1) -> dict[str, np.ndarray]:
        """z-depth (H, W) float32 metres (0 where no surface) and face ids (H, W) int32 (-1; ``face_plane`` has
        their planes).

        ``stride`` 1 casts every pixel's ray; larger strides cast the patch changes only (see the module); a pixel
        of a cell gets the face its top-left cast ray hit, which is on the same patch.
        """
        o, H, W = T_wc[:3, 3].astype(np.float32), K.height, K.width
        if stride <= 1:
            t, face = self._cast(o, ray_directions(K, T_wc))
        else:
            rays, R = camera_rays(K), T_wc[:3, :3].T.astype(np.float32)
            dirs = lambda px: np.take(rays, px, axis=0) @ R  # noqa: E731  (only the rays cast)
            # cast rays at pixel rows/columns 0, s, 2s, ... and the last one; cell (j, i) spans the pixels between
            us = np.unique(np.minimum(np.arange(0, W + stride - 1, stride), W - 1))
            vs = np.unique(np.minimum(np.arange(0, H + stride - 1, stride), H - 1))
            fc = self._cast(o, dirs((vs[:, None] * W + us[None, :]).reshape(-1)))[1].reshape(len(vs), len(us))
            pc = np.take(self._patch1, fc + 1)
            same = np.zeros(fc.shape, bool)
            same[:-1, :-1] = (pc[:-1, :-1] == pc[:-1, 1:]) & (pc[:-1, :-1] == pc[1:, :-1]) & (pc[:-1, :-1] == pc[1:, 1:])
            up = lambda a: np.repeat(np.repeat(a, stride, 0), stride, 1)[:H, :W].reshape(-1)  # noqa: E731
            face, same = up(fc), up(same)
            # on a plane n . x = c, 1 / z is affine in the pixel: A u + B v + C, per face (row 0: no face, 1 / z = 0)
            m = self.face_plane[:, :3].astype(np.float64) @ T_wc[:3, :3]
            k = self.face_plane[:, 3] - self.face_plane[:, :3].astype(np.float64) @ T_wc[:3, 3]
            k = np.where(np.abs(k) < 1e-9, np.inf, k)  # the camera on the plane: no depth from it
            abc = np.zeros((3, len(k) + 1), np.float32)
            abc[:, 1:] = np.stack([m[:, 0] / K.fx, m[:, 1] / K.fy, m[:, 2] - m[:, 0] * K.cx / K.fx - m[:, 1] * K.cy / K.fy]) / k
            u, v = _pixel_grid(W, H)
            f1 = face + 1
            with np.errstate(divide="ignore"):
                t = 1.0 / (np.take(abc[0], f1) * u + np.take(abc[1], f1) * v + np.take(abc[2], f1))
            cast = np.flatnonzero(~same)
            t[cast], face[cast] = self._cast(o, dirs(cast))
        return {"depth": np.where(face >= 0, t, np.float32(0)).reshape(H, W), "face": face.reshape(H, W), "eye": o}

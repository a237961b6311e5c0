"""Depth of the static model D_M at any pose: Open3D ray casting of the tile meshes (BVH, C++, all cores)."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from ..camera import Intrinsics, pixel_rays
from .mesh import Surface, TileMesh

__all__ = ["StaticRaycaster"]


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
    which tile (index into ``keys``), surface and wall segment of its tile a face belongs to.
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
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.faces))

    def render(self, K: Intrinsics, T_wc: np.ndarray) -> dict[str, np.ndarray]:
        """z-depth (H, W) float32 metres (0 where no surface), world normals (H, W, 3), face ids (H, W) int64 (-1), and
        the rays cast: origins and directions (H*W, 3), directions scaled so that t is z-depth."""
        o, d = pixel_rays(K, T_wc)
        hit = self.scene.cast_rays(o3d.core.Tensor(np.concatenate([o, d], 1)))
        t = hit["t_hit"].numpy()
        ok = np.isfinite(t)
        face = np.where(ok, hit["primitive_ids"].numpy().astype(np.int64), -1)
        return {"depth": np.where(ok, t, 0).reshape(K.height, K.width).astype(np.float32),
                "normal": hit["primitive_normals"].numpy().reshape(K.height, K.width, 3),
                "face": face.reshape(K.height, K.width), "origins": o, "directions": d}

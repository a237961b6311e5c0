"""Fusing frames onto any triangle mesh's vertices (a depth-fusion model when there is no map).

The same method as the tiled twin, with the mesh's vertices as the surface samples: the model's depth D_M by ray
casting, the vehicle mask, the four weights and the LAB accumulators; a vertex is seen by a frame when it projects
inside the image in front of the model's own depth there.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import torch

from .camera import Intrinsics, pixel_rays
from .dynamic import DynamicParams, frame_mask
from .fusion import C, ColourMode, WeightParams, accumulate, frame_weights, observation_sums, resolve

__all__ = ["MeshFusion"]


class MeshFusion:
    """Accumulators (C, V) over the vertices of a mesh; :meth:`colours` resolves them."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, dynamic: DynamicParams = DynamicParams(),
                 weights: WeightParams = WeightParams(), occlusion_m: float = 0.05) -> None:
        self.v = np.asarray(vertices, np.float64)
        self.normals = self._normals(self.v, faces)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(self.v.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
        self.acc = torch.zeros((C, len(self.v)))
        self.dynamic, self.weights, self.occlusion_m = dynamic, weights, occlusion_m

    @staticmethod
    def _normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        acc = np.zeros_like(v)
        for k in range(3):
            np.add.at(acc, f[:, k], n)
        return acc / np.maximum(np.linalg.norm(acc, axis=1, keepdims=True), 1e-12)

    def fuse(self, rgb: np.ndarray, depth: np.ndarray, K: Intrinsics, T_wc: np.ndarray) -> int:
        """Fuse one frame; returns how many vertices it coloured."""
        o, d = pixel_rays(K, T_wc)
        t = self.scene.cast_rays(o3d.core.Tensor(np.concatenate([o, d], 1)))["t_hit"].numpy()
        dm = np.where(np.isfinite(t), t, 0).reshape(K.height, K.width).astype(np.float32)
        mask = frame_mask(depth, dm, K, T_wc, self.dynamic)
        T_cw = np.linalg.inv(T_wc)
        p = self.v @ T_cw[:3, :3].T + T_cw[:3, 3]
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.round(K.fx * p[:, 0] / z + K.cx)
            vv = np.round(K.fy * p[:, 1] / z + K.cy)
        inside = (z > 0.1) & (u >= 0) & (u < K.width) & (vv >= 0) & (vv < K.height)
        idx = np.flatnonzero(inside)
        ui, vi = u[idx].astype(np.int64), vv[idx].astype(np.int64)
        seen = (np.abs(dm[vi, ui] - z[idx]) < self.occlusion_m) & ~mask[vi, ui]
        idx, ui, vi = idx[seen], ui[seen], vi[seen]
        if not len(idx):
            return 0
        w = frame_weights(rgb, depth, dm, self.v[idx], self.normals[idx], T_wc[:3, 3], (vi, ui), self.weights)
        colour = torch.from_numpy(rgb[vi, ui]).float() / 255.0
        accumulate(self.acc, torch.from_numpy(idx), observation_sums(colour, w))
        return int((w > 0).sum())

    def colours(self, mode: ColourMode = ColourMode.C) -> tuple[np.ndarray, np.ndarray]:
        """(V, 3) uint8 colours and (V,) observed."""
        rgb, obs = resolve(self.acc, mode)
        return (rgb.clamp(0, 1) * 255 + 0.5).to(torch.uint8).numpy(), obs.numpy()

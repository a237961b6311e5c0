"""The depth-fusion baseline (the paper's Table 2): Open3D's TSDF integration with colour on the same frames.

It uses ``open3d.t.geometry.VoxelBlockGrid`` (5 cm voxels by default). The legacy ``ScalableTSDFVolume`` returns
empty meshes with Open3D 0.20, whatever the input (a flat wall 2 m in front of the camera gives no voxel): its
``Integrate`` finds the volume units to allocate with ``PointCloud::CreateFromDepthImage(depth, ..., 1000.0, ...)``
on the RGBD image's depth, which is already float metres, and 0.20 divides float depth by that scale too (the
wall's points come out at 2 mm); only the units round the camera centre are allocated, and the surface falls in
none of them. ``tests/test_kinect.py`` keeps that finding checked. ``UniformTSDFVolume`` and ``VoxelBlockGrid`` are
not affected.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import open3d.core as o3c

from .camera import Intrinsics

__all__ = ["DepthFusion"]


class DepthFusion:
    """TSDF fusion of RGB-D frames into a voxel block grid, meshed by marching cubes."""

    def __init__(self, voxel_m: float = 0.05, depth_max_m: float = 20.0, block_count: int = 60_000,
                 device: str = "CPU:0") -> None:
        self.depth_max = depth_max_m
        self.device = o3c.Device(device)
        self.vbg = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=((1), (1), (3)), voxel_size=voxel_m, block_resolution=16, block_count=block_count,
            device=self.device)

    def integrate(self, rgb: np.ndarray, depth_m: np.ndarray, K: Intrinsics, T_wc: np.ndarray) -> None:
        """rgb: (H, W, 3) uint8; depth_m: (H, W) float32 metres, 0 invalid; T_wc: (4, 4)."""
        depth = o3d.t.geometry.Image(o3c.Tensor(np.round(depth_m * 1000).astype(np.uint16))).to(self.device)
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb))).to(self.device)
        intr = o3c.Tensor(K.K, o3c.float64)
        extr = o3c.Tensor(np.linalg.inv(T_wc), o3c.float64)
        blocks = self.vbg.compute_unique_block_coordinates(depth, intr, extr, 1000.0, self.depth_max)
        self.vbg.integrate(blocks, depth, color, intr, intr, extr, 1000.0, self.depth_max)

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """vertices (V, 3) float32 metres, faces (F, 3) int64, colours (V, 3) uint8 sRGB."""
        m = self.vbg.extract_triangle_mesh()
        colours = np.clip(m.vertex.colors.cpu().numpy() * 255 + 0.5, 0, 255).astype(np.uint8)
        return m.vertex.positions.cpu().numpy(), m.triangle.indices.cpu().numpy().astype(np.int64), colours

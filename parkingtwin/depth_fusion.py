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

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import open3d.core as o3c

from parkingtwin.camera import Intrinsics

__all__ = ["DepthFusion", "fuse_dataset", "fuse_in_clean_process"]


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


def fuse_dataset(root: str | Path, out: str | Path, voxel_m: float = 0.05, frames: int | None = None,
                 progress: bool = False) -> dict:
    """Depth fusion of an ICPARK-layout sequence (its corrected frames) into ``out`` (npz: vertices, faces, colours
    as :meth:`DepthFusion.mesh`); returns the seconds spent decoding, integrating and meshing, and the mesh's size."""
    from tqdm import tqdm

    from parkingtwin.datasets import IcparkDataset

    ds = IcparkDataset(root)
    n = len(ds) if frames is None else min(frames, len(ds))
    fusion = DepthFusion(voxel_m=voxel_m)
    decode_s = integrate_s = 0.0
    for i in tqdm(range(n), desc="depth fusion", unit="frame", disable=not progress):
        t = time.perf_counter()
        f = ds.frame(i)
        decode_s += time.perf_counter() - t
        t = time.perf_counter()
        fusion.integrate(f.rgb, f.depth, ds.K, f.T_wc)
        integrate_s += time.perf_counter() - t
    t = time.perf_counter()
    v, faces, colours = fusion.mesh()
    mesh_s = time.perf_counter() - t
    np.savez(out, vertices=v, faces=faces, colours=colours)
    return {"frames": n, "voxel_m": voxel_m, "decode_s": round(decode_s, 2), "integrate_s": round(integrate_s, 2),
            "integrate_ms_per_frame": round(1000 * integrate_s / max(n, 1), 2), "mesh_s": round(mesh_s, 2),
            "seconds": round(decode_s + integrate_s + mesh_s, 2), "vertices": int(len(v)), "faces": int(len(faces))}


def fuse_in_clean_process(root: str | Path, out: str | Path, voxel_m: float = 0.05, frames: int | None = None,
                          progress: bool = False) -> dict:
    """:func:`fuse_dataset` in a process of its own, as Open3D's users run it: inside a benchmark's process, after
    torch had fused frames there, Open3D's integration took 113 ms a frame against 60 in a clean one (issue 16)."""
    cmd = [sys.executable, "-m", "parkingtwin.depth_fusion", str(root), "--out", str(out), "--voxel", str(voxel_m)]
    cmd += ["--frames", str(frames)] if frames is not None else []
    cmd += [] if progress else ["--quiet"]
    done = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"depth fusion of {root} exited with {done.returncode} (its message is above)")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Open3D depth fusion (the paper's Table 2 baseline) of an ICPARK-layout "
                                             "sequence; prints one JSON line")
    ap.add_argument("dataset")
    ap.add_argument("--out", required=True, help="mesh (npz: vertices, faces, colours)")
    ap.add_argument("--voxel", type=float, default=0.05, help="voxel size in metres (0.05)")
    ap.add_argument("--frames", type=int, help="the first N frames (default: all)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    print(json.dumps(fuse_dataset(args.dataset, args.out, args.voxel, args.frames, progress=not args.quiet)))


if __name__ == "__main__":
    main()

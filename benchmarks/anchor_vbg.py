"""The anchor, as its users run it: Open3D's VoxelBlockGrid TSDF integration (colour) of an ICPARK-layout sequence,
in a clean process that imports only NumPy, OpenCV and Open3D (no parkingtwin, whose thread settings would change
Open3D's speed).

    .venv/bin/python benchmarks/anchor_vbg.py DATASET [--frames 200] [--voxel 0.05] [--bin 2]

The frames are decoded first (not timed), then integrated one by one; prints one JSON line. ``--bin B`` bins them
B x B first exactly as parkingtwin's fusion does (``parkingtwin.binning.bin_frame``, written out here so that this
process stays clean: OpenCV's area means of the colour, the mean of each block's observed depths, the camera whose
pixel centres are the block centres); 1: full size.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import open3d.core as o3c


def _binned(rgb: np.ndarray, depth_mm: np.ndarray, b: int) -> tuple[np.ndarray, np.ndarray]:
    """As ``parkingtwin.binning.bin_frame``: the colour's area means, the depth the mean of the observed (mm)."""
    H, W = depth_mm.shape
    h, w = H // b, W // b
    colour = cv2.resize(rgb[:h * b, :w * b], (w, h), interpolation=cv2.INTER_AREA)
    d = depth_mm[:h * b, :w * b].astype(np.float32) / np.float32(1000)
    num = cv2.resize(d, (w, h), interpolation=cv2.INTER_AREA)
    den = cv2.resize((d > 0).astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    metres = np.where(den > 0, num / np.maximum(den, 1e-6), np.float32(0))
    return np.ascontiguousarray(colour), np.round(metres * 1000).astype(np.uint16)


def _frames(root: Path, n: int, b: int) -> tuple[list, np.ndarray, int, int]:
    k = np.load(root / "K_rectified.npz")
    K = np.asarray(k["K"], float)
    first = np.loadtxt(root / "first_pose_osm.txt")
    names = sorted(p.stem for p in (root / "pose").glob("*.txt"))[:n]
    out = []
    for name in names:
        rgb = np.ascontiguousarray(cv2.imread(str(root / "color" / f"{name}.png"))[:, :, ::-1])
        depth = cv2.imread(str(root / "depth" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        if b > 1:
            rgb, depth = _binned(rgb, depth, b)
        out.append((rgb, depth, first @ np.loadtxt(root / "pose" / f"{name}.txt")))
    if b > 1:  # block (i, j) is centred on pixel (b i + (b - 1) / 2, b j + (b - 1) / 2)
        K = K.copy()
        K[0, 0] /= b
        K[1, 1] /= b
        K[0, 2] = (K[0, 2] - (b - 1) / 2) / b
        K[1, 2] = (K[1, 2] - (b - 1) / 2) / b
    return out, K, out[0][1].shape[1], out[0][1].shape[0]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--voxel", type=float, default=0.05)
    ap.add_argument("--bin", type=int, default=1, help="bin frames B x B first, as parkingtwin's fusion does (1: no)")
    ap.add_argument("--depth-max", type=float, default=20.0)
    args = ap.parse_args()
    frames, K, W, H = _frames(Path(args.dataset), args.frames, args.bin)
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)), voxel_size=args.voxel, block_resolution=16, block_count=60_000)
    intr = o3c.Tensor(K, o3c.float64)

    def integrate(rgb: np.ndarray, depth: np.ndarray, T_wc: np.ndarray) -> None:
        d, c = o3d.t.geometry.Image(o3c.Tensor(depth)), o3d.t.geometry.Image(o3c.Tensor(rgb))
        extr = o3c.Tensor(np.linalg.inv(T_wc), o3c.float64)
        blocks = vbg.compute_unique_block_coordinates(d, intr, extr, 1000.0, args.depth_max)
        vbg.integrate(blocks, d, c, intr, intr, extr, 1000.0, args.depth_max)

    integrate(*frames[0])  # warm-up
    t = time.perf_counter()
    for f in frames[1:]:
        integrate(*f)
    fps = (len(frames) - 1) / (time.perf_counter() - t)
    print(json.dumps({"benchmark": "anchor_vbg", "dataset": args.dataset, "frames": len(frames), "width": W,
                      "height": H, "bin": args.bin, "voxel_m": args.voxel, "fps": round(fps, 2),
                      "ms": round(1000 / fps, 2), "open3d": o3d.__version__}))


if __name__ == "__main__":
    main()

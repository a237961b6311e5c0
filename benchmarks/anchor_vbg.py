"""The anchor, as its users run it: Open3D's VoxelBlockGrid TSDF integration (colour) of an ICPARK-layout sequence,
in a clean process that imports only NumPy, OpenCV and Open3D (no parkingtwin, whose thread settings would change
Open3D's speed).

    .venv/bin/python benchmarks/anchor_vbg.py DATASET [--frames 200] [--voxel 0.05] [--width 640]

The frames are decoded first (not timed), then integrated one by one; prints one JSON line. ``--width`` bins the
frames to that width by block means first, as parkingtwin's fusion does (0: full size).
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


def _frames(root: Path, n: int, width: int) -> tuple[list, np.ndarray, int, int]:
    k = np.load(root / "K_rectified.npz")
    K, W, H = np.asarray(k["K"], float), int(k["W"]), int(k["H"])
    first = np.loadtxt(root / "first_pose_osm.txt")
    names = sorted(p.stem for p in (root / "pose").glob("*.txt"))[:n]
    b = max(1, W // width) if width else 1
    out = []
    for name in names:
        rgb = cv2.imread(str(root / "color" / f"{name}.png"))[:, :, ::-1]
        depth = cv2.imread(str(root / "depth" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        if b > 1:  # block means; depth over its valid pixels
            h, w = H // b, W // b
            rgb = rgb[:h * b, :w * b].reshape(h, b, w, b, 3).mean((1, 3)).astype(np.uint8)
            d = depth[:h * b, :w * b].reshape(h, b, w, b).astype(np.float32)
            cnt = (d > 0).sum((1, 3))
            depth = np.where(cnt > 0, d.sum((1, 3)) / np.maximum(cnt, 1), 0).round().astype(np.uint16)
        out.append((np.ascontiguousarray(rgb), depth, first @ np.loadtxt(root / "pose" / f"{name}.txt")))
    if b > 1:
        K = K.copy()
        K[0, 0] /= b
        K[1, 1] /= b
        K[0, 2] = (K[0, 2] + 0.5) / b - 0.5
        K[1, 2] = (K[1, 2] + 0.5) / b - 0.5
    return out, K, out[0][1].shape[1], out[0][1].shape[0]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--voxel", type=float, default=0.05)
    ap.add_argument("--width", type=int, default=0, help="bin frames to this width first (0: full size)")
    ap.add_argument("--depth-max", type=float, default=20.0)
    args = ap.parse_args()
    frames, K, W, H = _frames(Path(args.dataset), args.frames, args.width)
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
                      "height": H, "voxel_m": args.voxel, "fps": round(fps, 2), "ms": round(1000 / fps, 2),
                      "open3d": o3d.__version__}))


if __name__ == "__main__":
    main()

"""Benchmark: ROS recordings. Writes the first N frames of an ICPARK-layout sequence as a ZED robot records them
(JPEG colour, 32FC1 depth, odometry and tf, MCAP), then times the reader: the indexing pass and the decoding of
every frame at full size (colour, depth, pose), in frames/s, against the folder reader on the same frames.

    .venv/bin/python benchmarks/bench_bag.py DATASET [--frames 300] [--storage mcap|sqlite3] [--keep DIR]

Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from parkingtwin.bags import BagDataset, BagOptions, Camera
from parkingtwin.bags.write import BagEncoding, write_bag
from parkingtwin.datasets import IcparkDataset


def _decode_all(ds, n: int) -> float:
    t = time.perf_counter()
    for i in range(n):
        f = ds.frame(i)
        assert f.rgb.shape[2] == 3 and np.isfinite(f.T_wc).all()
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--storage", choices=["mcap", "sqlite3"], default="mcap")
    ap.add_argument("--keep", help="write the bag here (kept) instead of a temporary folder")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.keep or tmp) / f"zed_{args.storage}"
        t = time.perf_counter()
        encoding = BagEncoding(camera=Camera.ZED, storage=args.storage, colour="jpeg", depth="32FC1")
        got = write_bag(args.dataset, out, encoding, frames=args.frames, progress=True)
        write_s = time.perf_counter() - t
        world = tuple(np.array(got["world_from_odom"]).reshape(-1))
        t = time.perf_counter()
        ds = BagDataset(got["bag"], BagOptions(camera=Camera.ZED, world_from_odom=world))
        index_s = time.perf_counter() - t
        n = len(ds)
        bag_s = _decode_all(ds, n)
        folder_s = _decode_all(IcparkDataset(args.dataset), n)
        print(json.dumps({
            "dataset": args.dataset, "frames": n, "width": ds.K.width, "height": ds.K.height, "storage": args.storage,
            "bag_mb": round(got["bytes"] / 1e6, 1), "write_s": round(write_s, 2), "index_s": round(index_s, 3),
            "bag_decode_fps": round(n / bag_s, 2), "bag_fps_with_index": round(n / (bag_s + index_s), 2),
            "folder_decode_fps": round(n / folder_s, 2), "skipped": ds.skipped,
            "machine": f"{platform.machine()}, {__import__('os').cpu_count()} CPUs"}))


if __name__ == "__main__":
    main()

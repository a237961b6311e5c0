"""Benchmark: batch reconstruction on a local Dask cluster against the single-process run, on the same frames.

    .venv/bin/python benchmarks/bench_dask.py DATASET [--frames 200] [--workers 1 2]

Each run is its own ``parkingtwin reconstruct`` process into a new store, as a user runs it (the Dask ones with
``--workers N``: real worker processes on 127.0.0.1). Prints the fusion seconds (frames to store, without bake and
export), the whole command's seconds, the speed-up over the single process and the largest difference of the sums.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil
import torch

from parkingtwin.tiles.store import TileStore


def subset(dataset: Path, frames: int, out: Path) -> Path:
    """The first ``frames`` frames of an ICPARK-layout dataset, linked (the sequence's own files otherwise)."""
    shutil.copytree(dataset, out, ignore=shutil.ignore_patterns("color", "depth", "pose", "gt", "eval"))
    names = sorted((p.stem for p in (dataset / "pose").glob("*.txt")), key=int)[:frames]
    for sub in ("color", "depth", "pose", "gt/mask"):
        (out / sub).mkdir(parents=True, exist_ok=True)
        for n in names:
            for src in (dataset / sub).glob(f"{n}.*"):
                (out / sub / src.name).symlink_to(src.resolve())
    exposure = dataset / "exposure.txt"  # one line per frame, after a header of comments
    if exposure.exists():
        lines = exposure.read_text().splitlines()
        keep = [ln for ln in lines if ln.startswith("#") or ln.split()[0] in set(names)]
        (out / "exposure.txt").write_text("\n".join(keep) + "\n")
    if (dataset / "gt" / "scene.json").exists():
        shutil.copy(dataset / "gt" / "scene.json", out / "gt" / "scene.json")
    return out


def run(dataset: Path, store: Path, extra: list[str]) -> dict:
    t = time.perf_counter()
    cmd = [str(Path(sys.executable).with_name("parkingtwin")), "reconstruct", str(dataset), "--store", str(store),
           "--json", *extra]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode:
        raise SystemExit(f"{' '.join(cmd)}: {done.stderr.strip()[-2000:]}")
    out = done.stdout
    r = json.loads(out.strip().splitlines()[-1])
    r["wall_s"] = round(time.perf_counter() - t, 2)
    return r


def largest_difference(a: Path, b: Path) -> float:
    sa, sb = TileStore.open(a), TileStore.open(b)
    worst = 0.0
    for t in sa.tiles:
        if not sa.state_info(t):
            continue
        x, y = sa.load_state(t), sb.load_state(t)
        for p, q in ((x.floor, y.floor), (x.wall, y.wall), (x.ceiling, y.ceiling)):
            if p.numel():
                worst = max(worst, float((p - q).abs().max()) / max(float(p.abs().max()), 1e-12))
    return worst


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        ds = subset(args.dataset, args.frames, tmp / "ds")
        base = run(ds, tmp / "one.zarr", [])
        print(f"machine: {platform.machine()}, {psutil.cpu_count()} cpus, torch {torch.__version__}")
        print(f"single process: fuse {base['seconds']:.1f} s ({base['fuse_fps']:.1f} frames/s), "
              f"command {base['wall_s']:.1f} s")
        for n in args.workers:
            r = run(ds, tmp / f"dask{n}.zarr", ["--workers", str(n)])
            diff = largest_difference(tmp / "one.zarr", tmp / f"dask{n}.zarr")
            print(f"dask --workers {n} ({r['partitions']} partitions): fuse {r['seconds']:.1f} s "
                  f"({r['frames_per_s']:.1f} frames/s, x{base['seconds'] / r['seconds']:.2f} of the single process), "
                  f"command {r['wall_s']:.1f} s; largest difference of the sums {diff:.1e} (relative)")


if __name__ == "__main__":
    main()

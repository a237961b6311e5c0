"""Benchmark: stream synthetic frame updates over a whole lot through the tile cache into the store.

    .venv/bin/python benchmarks/bench_store.py [--frames 10000] [--cache-mb 512] [--store STORE]

A camera path sweeps the lot's lanes; every frame adds observations to the tiles within 10 m (a frame's view), the
cache evicts and checkpoints tiles under its budget. Prints peak RSS at 1,000 and at the end, throughputs, bytes.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import psutil
from tqdm import tqdm

from parkingtwin.params import Params
from parkingtwin.tiles.build import build_geometry
from parkingtwin.tiles.cache import TileCache
from parkingtwin.tiles.store import TileStore
from parkingtwin.tiles.synthetic import synthetic_update

MAP = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ICPARK.osm"


def path_xy(store: TileStore, frames: int) -> np.ndarray:
    """A boustrophedon over the lot at 8 m row spacing, ~0.05 m per frame (5 km/h at 30 FPS), looped as needed."""
    w, h = store.grid.ni * store.grid.size_m, store.grid.nj * store.grid.size_m
    rows = np.arange(4.0, h - 4.0, 8.0)
    pts = []
    for k, y in enumerate(rows):
        xs = np.arange(4.0, w - 4.0, 0.5)
        pts.append(np.column_stack([xs if k % 2 == 0 else xs[::-1], np.full(len(xs), y)]))
    pts = np.concatenate(pts)
    return pts[np.arange(frames) % len(pts)]


def rss_mb() -> float:
    return psutil.Process().memory_info().rss / 2**20


def _stream(store: TileStore, frames: int, cache_mb: float, per_tile: int) -> dict:
    """``frames`` synthetic updates along the path through a cache of ``cache_mb``; peaks, times, cache stats."""
    xy = path_xy(store, frames)
    rng = np.random.default_rng(0)
    cache = TileCache(store, cache_mb)
    peak, peak_1000, fuse_s, touched = 0.0, 0.0, 0.0, 0
    t0 = time.perf_counter()
    for k in tqdm(range(frames), unit="frame", mininterval=2):
        update = synthetic_update(store, xy[k], rng, per_tile=per_tile)
        t = time.perf_counter()
        for tile, obs in update.items():
            cache.fuse(tile, "bench", k, obs)
        fuse_s += time.perf_counter() - t
        touched += len(update)
        if k % 50 == 0 or k == frames - 1:
            peak = max(peak, rss_mb())
        if k == 999:
            peak_1000 = peak
    flushed = cache.flush()
    total_s = time.perf_counter() - t0
    stats = cache.stats
    cache.close()
    return {"tiles_touched_per_frame": round(touched / frames, 2), "peak_rss_mb_at_1000": round(peak_1000, 1),
            "peak_rss_mb_at_end": round(peak, 1),
            "rss_growth_1000_to_end": round(peak / peak_1000 - 1, 4) if peak_1000 else None,
            "frames_per_s": round(frames / total_s, 1), "fuse_ms_per_frame": round(1000 * fuse_s / frames, 2),
            "flushes": stats.flushes + flushed, "evictions": stats.evictions,
            "flush_mb_per_s": round(stats.bytes_flushed / 2**20 / max(total_s - fuse_s, 1e-9), 1)}


def _read_back(store: TileStore) -> dict:
    """Load throughput: every fused tile read back once; the bytes its state takes."""
    fused = [t for t in store.tiles if store.state_info(t)]
    t = time.perf_counter()
    for tile in fused:
        store.load_state(tile)
    load_s = time.perf_counter() - t
    state_bytes = sum(f.stat().st_size for f in (Path(store.path) / "state").rglob("*") if f.is_file())
    tile_mb = store.load_state(fused[0]).nbytes / 2**20
    return {"tile_state_mb": round(tile_mb, 1), "tiles_fused": len(fused),
            "load_tiles_per_s": round(len(fused) / load_s, 1), "load_mb_per_s": round(len(fused) * tile_mb / load_s, 1),
            "state_bytes_per_fused_tile": int(state_bytes / max(len(fused), 1))}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--cache-mb", type=float, default=512)
    ap.add_argument("--per-tile", type=int, default=20_000, help="observations per touched tile per frame")
    ap.add_argument("--map", default=str(MAP))
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            store, _, _ = build_geometry(args.map, tmp / "twin.zarr", Params())
        store = TileStore.open(store.path, "r+")
        result = {"benchmark": "store", "frames": args.frames, "cache_mb": args.cache_mb,
                  **_stream(store, args.frames, args.cache_mb, args.per_tile), **_read_back(store),
                  "machine": f"{platform.machine()} {psutil.cpu_count()} cores, "
                             f"{round(psutil.virtual_memory().total / 2**30)} GiB"}
        print(json.dumps(result))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()

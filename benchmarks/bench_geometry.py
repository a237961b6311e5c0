"""Benchmark: the whole ICPARK floor from OSM to a written store (plan, every tile's mesh and samples, zarr).

    .venv/bin/python benchmarks/bench_geometry.py [--map MAP] [--repeat 3]

Prints one line per stage (median of the repeats, seconds) and a JSON line with every figure.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import statistics
import tempfile
import time
import warnings
from pathlib import Path

import psutil

from parkingtwin.geometry import build_static_twin
from parkingtwin.osm import read_floorplan
from parkingtwin.params import Params
from parkingtwin.tiles import TileGrid
from parkingtwin.tiles.build import assemble, mesh_quality
from parkingtwin.tiles.store import TileStore

MAP = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ICPARK.osm"


def run_once(map_path: Path, out: Path, params: Params) -> tuple[dict, TileStore]:
    t = [time.perf_counter()]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plan = read_floorplan(map_path, params.map)
    t.append(time.perf_counter())
    grid = TileGrid.covering(plan.site.bounds, params.tiles.size_m)
    twin = build_static_twin(plan, params.geometry, grid.all(), grid.size_m)
    t.append(time.perf_counter())
    store = TileStore.create(out, twin, params, grid)
    t.append(time.perf_counter())
    return {"plan_s": t[1] - t[0], "twin_s": t[2] - t[1], "store_s": t[3] - t[2], "total_s": t[3] - t[0]}, store


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--map", default=str(MAP))
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    params = Params()
    runs = []
    tmp = Path(tempfile.mkdtemp())
    try:
        for k in range(args.repeat):
            times, store = run_once(Path(args.map), tmp / f"s{k}.zarr", params)
            runs.append(times)
        q = mesh_quality(assemble(store))
        info = store.info()
        med = {k: round(statistics.median(r[k] for r in runs), 3) for k in runs[0]}
        result = {
            "benchmark": "geometry",
            "map": Path(args.map).name,
            **med,
            "tiles": info["tiles"],
            "vertices": info["vertices"],
            "faces": info["faces"],
            "parking_spaces": info["map"]["parking_spaces"],
            "extent_m": info["map"]["extent_m"],
            "bytes_on_disk": info["bytes_on_disk"],
            "open_edges": q["open_edges"],
            "watertight": q["watertight"],
            "peak_rss_mb": round(psutil.Process().memory_info().rss / 2**20, 1),
            "machine": f"{platform.machine()} {psutil.cpu_count()} cores, "
            f"{round(psutil.virtual_memory().total / 2**30)} GiB",
            "repeat": args.repeat,
        }
        for k in ("plan_s", "twin_s", "store_s", "total_s"):
            print(f"{k:>10}: {med[k]:.3f} s")
        print(json.dumps(result))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()

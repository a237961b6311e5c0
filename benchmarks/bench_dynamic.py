"""Benchmark: the vehicle-mask rules of parkingtwin/dynamic.py against the sim's GT masks.

    .venv/bin/python benchmarks/bench_dynamic.py DATASET [--every 5]

DATASET is a `parkingtwin sim` output. The static model is built from the dataset's map.osm with default parameters.
Prints IoU, precision and recall per rule (pixels pooled over the frames) and the time of the fields and of each rule.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
import warnings
from pathlib import Path

import cv2
import numpy as np
import psutil

from parkingtwin.datasets import IcparkDataset
from parkingtwin.dynamic import RULES, DynamicParams, constraint_fields, vehicle_mask
from parkingtwin.eval import mask_scores
from parkingtwin.geometry import build_static_twin
from parkingtwin.geometry.raycast import StaticRaycaster
from parkingtwin.osm import read_floorplan
from parkingtwin.params import Params
from parkingtwin.tiles import TileGrid


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--every", type=int, default=5)
    args = ap.parse_args()
    ds = IcparkDataset(args.dataset)
    p = Params()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plan = read_floorplan(Path(args.dataset) / "map.osm", p.map)
    grid = TileGrid.covering(plan.site.bounds, p.tiles.size_m)
    twin = build_static_twin(plan, p.geometry, grid.all(), grid.size_m)
    rc = StaticRaycaster(twin.meshes)
    counts = {r: np.zeros(3) for r in RULES}  # tp, fp, fn
    t_render = t_fields = 0.0
    t_rule = {r: 0.0 for r in RULES}
    n = 0
    for i in range(0, len(ds), args.every):
        f = ds.frame(i)
        gt = cv2.imread(str(Path(args.dataset) / "gt" / "mask" / f"{ds.names[i]}.png"), cv2.IMREAD_UNCHANGED) > 0
        t = time.perf_counter()
        dm = rc.render(ds.K, f.T_wc)["depth"]
        t_render += time.perf_counter() - t
        t = time.perf_counter()
        fields = constraint_fields(f.depth, dm, ds.K, f.T_wc, full=True)
        t_fields += time.perf_counter() - t
        for r in RULES:
            t = time.perf_counter()
            m = vehicle_mask(fields, DynamicParams(), r)
            t_rule[r] += time.perf_counter() - t
            counts[r] += [(m & gt).sum(), (m & ~gt).sum(), (~m & gt).sum()]
        n += 1
    rows = {}
    for r, (tp, fp, fn) in counts.items():
        rows[r] = {k: round(v, 4) for k, v in mask_scores(tp, fp, fn).items()} | {
            "ms_per_frame": round(1000 * t_rule[r] / n, 2)
        }
        print(
            f"{r:>13}: IoU {rows[r]['iou']:.3f}  precision {rows[r]['precision']:.3f}  recall {rows[r]['recall']:.3f}  "
            f"{rows[r]['ms_per_frame']:.1f} ms"
        )
    print(json.dumps({"benchmark": "dynamic", "dataset": args.dataset, "frames": n, "width": ds.K.width,
                      "height": ds.K.height, "rules": rows, "static_depth_ms": round(1000 * t_render / n, 2),
                      "fields_ms": round(1000 * t_fields / n, 2),
                      "machine": f"{platform.machine()} {psutil.cpu_count()} cores"}))


if __name__ == "__main__":
    main()

"""Benchmark: the vehicle-mask rules of parkingtwin/dynamic.py against the sim's GT masks.

    .venv/bin/python benchmarks/bench_dynamic.py DATASET [--every 5]

DATASET is a `parkingtwin sim` output. The static model is built from the dataset's map.osm with default parameters.
Prints IoU, precision and recall per rule (pixels pooled over the frames) and the time of the fields and of each rule;
then, for the mask fusion uses (``frame_mask``, the default rule), where it fails: the scores by the pixel's observed
distance (0-5, 5-10, 10-20, beyond 20 m), for pixels without depth, and near the image border (a car half out of the
frame), and the vehicle pixels it misses that would still give colour (off the mask's guard band, on the model, depth
agreeing: :func:`parkingtwin.fusion.colour_pixels`), the ones that actually leak into the twin.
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
from parkingtwin.dynamic import RULES, DynamicParams, constraint_fields, frame_mask, vehicle_mask
from parkingtwin.eval import mask_scores
from parkingtwin.fusion import colour_pixels
from parkingtwin.geometry import build_static_twin
from parkingtwin.geometry.raycast import StaticRaycaster
from parkingtwin.osm import read_floorplan
from parkingtwin.params import Params
from parkingtwin.tiles import TileGrid

BANDS_M = ((0.0, 5.0), (5.0, 10.0), (10.0, 20.0), (20.0, np.inf))
BORDER = 0.05  # of the image's width: a vehicle pixel this near an edge belongs to a car partly out of the frame


def _splits(depth: np.ndarray) -> dict[str, np.ndarray]:
    """(H, W) bool per class of pixel: by observed distance, no depth, near the border."""
    has = depth > 0
    out = {f"{a:g}-{b:g} m": has & (depth >= a) & (depth < b) for a, b in BANDS_M}
    out["no depth"] = ~has
    h, w = depth.shape
    b = max(1, int(round(BORDER * w)))
    edge = np.zeros((h, w), bool)
    edge[:b], edge[-b:], edge[:, :b], edge[:, -b:] = True, True, True, True
    out["near the border"] = edge
    return out


def _where_it_fails(counts: dict, leak: list, frame, dm: np.ndarray, gt: np.ndarray, ds, p: Params) -> None:
    """Add one frame's (tp, fp, fn) per class of pixel and its leaking pixels (missed, yet giving colour)."""
    m = frame_mask(frame.depth, dm, ds.K, frame.T_wc, p.dynamic)
    for name, sel in _splits(frame.depth).items():
        counts.setdefault(name, np.zeros(3))
        counts[name] += [(m & gt & sel).sum(), (m & ~gt & sel).sum(), (~m & gt & sel).sum()]
    use = colour_pixels(frame.depth, dm, m, p.fusion, p.dynamic.dilate_px)
    leak[0] += int((gt & ~m & use).sum())
    leak[1] += int((gt & ~m).sum())
    leak[2] += int(gt.sum())


def _report_failures(counts: dict, leak: list) -> dict:
    rows = {}
    for name, (tp, fp, fn) in counts.items():
        rows[name] = {k: round(v, 4) for k, v in mask_scores(tp, fp, fn).items()} | {"gt_px": int(tp + fn)}
        print(f"  {name:>16}: IoU {rows[name]['iou']:.3f}  precision {rows[name]['precision']:.3f}  recall "
              f"{rows[name]['recall']:.3f}  ({int(tp + fn):,} vehicle pixels)")
    out = {"by_class": rows, "missed_px": leak[1], "leaking_px": leak[0],
           "leaking_share_of_missed": round(leak[0] / max(leak[1], 1), 4),
           "leaking_share_of_vehicle": round(leak[0] / max(leak[2], 1), 5)}
    print(f"  missed vehicle pixels that would still give colour: {leak[0]:,} of {leak[1]:,} missed "
          f"({100 * out['leaking_share_of_missed']:.1f} %; {100 * out['leaking_share_of_vehicle']:.2f} % of all "
          "vehicle pixels)")
    return out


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
    failing: dict = {}
    leak = [0, 0, 0]  # leaking, missed, all vehicle pixels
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
        _where_it_fails(failing, leak, f, dm, gt, ds, p)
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
    print(f"where the mask fusion uses ({DynamicParams().rule}) fails:")
    failures = _report_failures(failing, leak)
    print(json.dumps({"benchmark": "dynamic", "dataset": args.dataset, "frames": n, "width": ds.K.width,
                      "height": ds.K.height, "rules": rows, "where_it_fails": failures,
                      "static_depth_ms": round(1000 * t_render / n, 2),
                      "fields_ms": round(1000 * t_fields / n, 2),
                      "machine": f"{platform.machine()} {psutil.cpu_count()} cores"}))


if __name__ == "__main__":
    main()

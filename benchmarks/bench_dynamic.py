"""Benchmark: the vehicle-mask rules of parkingtwin/dynamic.py against the sim's GT masks, and where the mask fails.

    .venv/bin/python benchmarks/bench_dynamic.py DATASET [--every 5] [--pictures DIR] [--worst 6]

DATASET is a `parkingtwin sim` output. The static model is built from the dataset's map.osm with default parameters.
Each scored frame is worked on as fusion works on it: binned to ``[fusion] max_width_px``, the model's depth D_M cast at
``[dynamic] static_depth_stride``; a mask is scored at the frame's full size (each binned pixel counts for its block,
as ``reconstruct`` scores it), pixels pooled over the frames. Prints IoU, precision and recall per rule and the time
of the fields and of each rule; then, for the mask fusion uses (``frame_mask``, the default rule), where it fails:

- by pixel: the pixel's observed distance (0-5, 5-10, 10-20, beyond 20 m), pixels without depth, near the image
  border;
- by vehicle (where the sim wrote ``gt/vehicle/`` and ``gt/scene.json``): the vehicle's distance in the frame (the
  median observed depth of its pixels, the model's behind it where none has depth), its colour (dark, white or grey,
  coloured), whether it is parked or moves, whether most of its pixels have depth, whether the frame's edge cuts it;
  a false pixel counts for the vehicle nearest to it (none within 5 % of the frame's width: "no vehicle near");
- the vehicle pixels it misses that would still give colour (off the mask's guard band, on the model, depth agreeing:
  :func:`parkingtwin.fusion.colour_pixels`), the ones that actually leak into the twin.

``--pictures DIR`` writes ``DIR/worst_frames.png``: for the ``--worst`` frames with the most wrong pixels, the GT
mask, the predicted mask and their difference (green found, red false, blue missed) over the frame.
"""

from __future__ import annotations

import argparse
import heapq
import json
import platform
import time
import warnings
from pathlib import Path

import cv2
import numpy as np
import psutil

from parkingtwin.binning import bin_factor, bin_frame, unbin_mask
from parkingtwin.datasets import IcparkDataset
from parkingtwin.dynamic import RULES, constraint_fields, frame_mask, vehicle_mask
from parkingtwin.eval import mask_scores
from parkingtwin.fusion import colour_pixels
from parkingtwin.geometry import build_static_twin
from parkingtwin.geometry.raycast import StaticRaycaster
from parkingtwin.osm import read_floorplan
from parkingtwin.params import Params
from parkingtwin.tiles import TileGrid

BANDS_M = ((0.0, 5.0), (5.0, 10.0), (10.0, 20.0), (20.0, np.inf))
BORDER = 0.05  # of the image's width: a vehicle pixel this near an edge belongs to a car partly out of the frame


# the by-vehicle table's rows, in order: distance, colour, motion, depth, the frame's edge
VEHICLE_ROWS = ([f"at {a:g}-{b:g} m" for a, b in BANDS_M] + ["dark", "white or grey", "coloured", "unknown", "parked",
                "moves", "mostly with depth", "mostly holes", "whole in the frame", "cut by the frame's edge",
                "no vehicle near"])


def _band(d: float) -> str:
    return next(f"{a:g}-{b:g} m" for a, b in BANDS_M if a <= d < b)


def _near_border(shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: the pixels within ``BORDER`` of the image's width from its edge."""
    h, w = shape
    b = max(1, int(round(BORDER * w)))
    edge = np.ones((h, w), bool)
    edge[b:-b, b:-b] = False
    return edge


def _pixel_classes(depth: np.ndarray) -> dict[str, np.ndarray]:
    """(H, W) bool per class of pixel: by observed distance, no depth, near the border."""
    has = depth > 0
    out = {f"{a:g}-{b:g} m": has & (depth >= a) & (depth < b) for a, b in BANDS_M}
    out["no depth"] = ~has
    out["near the border"] = _near_border(depth.shape)
    return out


def _colour_class(albedo: list[float]) -> str:
    c = np.asarray(albedo, float)
    if c.mean() < 0.12:
        return "dark"
    return "white or grey" if c.max() - c.min() < 0.08 else "coloured"


def _vehicle_kinds(scene: dict) -> dict[int, dict[str, str]]:
    """Per vehicle id: its colour class and whether it is parked or moves."""
    return {v["id"]: {"colour": _colour_class(v["colour"]), "motion": "parked" if v["kind"] == "parked" else "moves"}
            for v in scene["vehicles"]}


def _by_vehicle(counts: dict, m: np.ndarray, gt_id: np.ndarray, depth: np.ndarray, dm: np.ndarray,
                kinds: dict[int, dict[str, str]]) -> None:
    """Add one frame's (tp, fp, fn) per class of vehicle; ``m`` (H, W) bool, ``gt_id`` (H, W) id + 1 (0: none),
    ``depth`` and ``dm`` (H, W) metres."""
    H, W = gt_id.shape
    gt = gt_id > 0
    dist, nearest = cv2.distanceTransformWithLabels((~gt).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5,
                                                    labelType=cv2.DIST_LABEL_PIXEL)
    owner = gt_id.reshape(-1)[np.flatnonzero(gt)][nearest.reshape(-1) - 1].reshape(H, W) if gt.any() else gt_id
    owner = np.where(dist <= BORDER * W, owner, 0)  # a false pixel: the nearest vehicle's, if near enough
    n = int(gt_id.max()) + 1
    tp = np.bincount(gt_id[m & gt], minlength=n)
    fn = np.bincount(gt_id[~m & gt], minlength=n)
    fp = np.bincount(owner[m & ~gt], minlength=n)
    counts.setdefault("no vehicle near", np.zeros(3))[1] += fp[0]
    valid = np.bincount(gt_id[gt & (depth > 0)], minlength=n)
    cut = np.bincount(gt_id[gt & _near_border((H, W))], minlength=n) > 0
    for k in np.flatnonzero(tp + fn):  # the vehicles in the frame
        px = gt_id == k
        d = depth[px & (depth > 0)]
        far = float(np.median(d)) if len(d) else float(np.median(np.where(dm[px] > 0, dm[px], np.inf)))
        kind = kinds.get(int(k) - 1, {"colour": "unknown", "motion": "unknown"})
        for name in (f"at {_band(far)}", kind["colour"], kind["motion"],
                     "mostly holes" if valid[k] < 0.5 * (tp[k] + fn[k]) else "mostly with depth",
                     "cut by the frame's edge" if cut[k] else "whole in the frame"):
            counts.setdefault(name, np.zeros(3))
            counts[name] += [tp[k], fp[k], fn[k]]


def _report(title: str, counts: dict) -> dict:
    rows = {}
    print(title)
    for name, (tp, fp, fn) in counts.items():
        rows[name] = {k: round(v, 4) for k, v in mask_scores(tp, fp, fn).items()} | {"gt_px": int(tp + fn),
                                                                                   "false_px": int(fp)}
        print(f"  {name:>24}: IoU {rows[name]['iou']:.3f}  precision {rows[name]['precision']:.3f}  recall "
              f"{rows[name]['recall']:.3f}  ({int(tp + fn):,} vehicle pixels, {int(fp):,} false)")
    return rows


def _picture(rgb: np.ndarray, gt: np.ndarray, m: np.ndarray, width: int = 320) -> np.ndarray:
    """One row: the GT mask, the predicted mask and their difference over the (binned) frame, each ``width`` wide."""
    def over(sel_colours: list) -> np.ndarray:
        out = rgb.astype(np.float32) * 0.55
        for sel, colour in sel_colours:
            out[sel] = 0.35 * rgb[sel] + 0.65 * np.array(colour, np.float32)
        return out.astype(np.uint8)

    panels = [over([(gt, (230, 40, 40))]), over([(m, (40, 200, 40))]),
              over([(m & gt, (40, 200, 40)), (m & ~gt, (230, 40, 40)), (~m & gt, (40, 80, 255))])]
    h = int(round(rgb.shape[0] * width / rgb.shape[1]))
    return np.concatenate([cv2.resize(p, (width, h), interpolation=cv2.INTER_AREA) for p in panels], 1)


def _setup(dataset: str) -> tuple:
    ds = IcparkDataset(dataset)
    p = Params()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plan = read_floorplan(Path(dataset) / "map.osm", p.map)
    grid = TileGrid.covering(plan.site.bounds, p.tiles.size_m)
    rc = StaticRaycaster(build_static_twin(plan, p.geometry, grid.all(), grid.size_m).meshes)
    scene = Path(dataset) / "gt" / "scene.json"
    kinds = _vehicle_kinds(json.loads(scene.read_text())) if scene.exists() else {}
    return ds, p, rc, kinds


def _score_frame(state: dict, ds, i: int, p: Params, rc: StaticRaycaster, kinds: dict) -> None:
    """Every rule's counts and times, and the default mask's failures, of frame ``i``."""
    f, root = ds.frame(i), Path(ds.root)
    which = root / "gt" / "vehicle" / f"{ds.names[i]}.png"
    gt_id = cv2.imread(str(which), cv2.IMREAD_UNCHANGED) if which.exists() else None
    gt = gt_id > 0 if gt_id is not None else cv2.imread(str(root / "gt" / "mask" / f"{ds.names[i]}.png"),
                                                          cv2.IMREAD_UNCHANGED) > 0
    b = bin_factor(f.depth.shape[1], p.fusion.max_width_px)
    rgb, depth, K = bin_frame(f.rgb, f.depth, ds.K, b) if b > 1 else (f.rgb, f.depth, ds.K)
    t = time.perf_counter()
    dm = rc.render(K, f.T_wc, p.dynamic.static_depth_stride)["depth"]
    state["t_render"] += time.perf_counter() - t
    t = time.perf_counter()
    fields = constraint_fields(depth, dm, K, f.T_wc, p.dynamic, full=True)
    state["t_fields"] += time.perf_counter() - t
    full = gt.shape
    for r in RULES:
        t = time.perf_counter()
        m = unbin_mask(vehicle_mask(fields, p.dynamic, r), b, full)
        state["t_rule"][r] += time.perf_counter() - t
        state["rules"][r] += [(m & gt).sum(), (m & ~gt).sum(), (~m & gt).sum()]
    mb = frame_mask(depth, dm, K, f.T_wc, p.dynamic)
    m, dm_full = unbin_mask(mb, b, full), cv2.resize(dm, full[::-1], interpolation=cv2.INTER_NEAREST)
    for name, sel in _pixel_classes(f.depth).items():
        state["pixels"].setdefault(name, np.zeros(3))
        state["pixels"][name] += [(m & gt & sel).sum(), (m & ~gt & sel).sum(), (~m & gt & sel).sum()]
    if gt_id is not None:
        _by_vehicle(state["vehicles"], m, gt_id, f.depth, dm_full, kinds)
    use = unbin_mask(colour_pixels(depth, dm, mb, p.fusion, p.dynamic.dilate_px), b, full)
    state["leak"] += [int((gt & ~m & use).sum()), int((gt & ~m).sum()), int(gt.sum())]
    wrong = int((m != gt).sum())
    item = (wrong, i, _picture(rgb, gt[::b, ::b][:rgb.shape[0], :rgb.shape[1]], mb))
    (heapq.heappushpop if len(state["worst"]) >= state["keep"] else heapq.heappush)(state["worst"], item)
    state["n"] += 1


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--every", type=int, default=5)
    ap.add_argument("--pictures", default=None, help="write DIR/worst_frames.png")
    ap.add_argument("--worst", type=int, default=6, help="frames in the picture (6)")
    args = ap.parse_args()
    ds, p, rc, kinds = _setup(args.dataset)
    state = {"rules": {r: np.zeros(3) for r in RULES}, "t_rule": dict.fromkeys(RULES, 0.0), "t_render": 0.0,
             "t_fields": 0.0, "pixels": {}, "vehicles": {}, "leak": np.zeros(3, np.int64), "worst": [],
             "keep": args.worst, "n": 0}
    for i in range(0, len(ds), args.every):
        _score_frame(state, ds, i, p, rc, kinds)
    n = state["n"]
    rows = {r: {k: round(v, 4) for k, v in mask_scores(*state["rules"][r]).items()}
            | {"ms_per_frame": round(1000 * state["t_rule"][r] / n, 2)} for r in RULES}
    for r, row in rows.items():
        print(f"{r:>13}: IoU {row['iou']:.3f}  precision {row['precision']:.3f}  recall {row['recall']:.3f}  "
              f"{row['ms_per_frame']:.1f} ms")
    by_pixel = _report(f"where the mask fusion uses ({p.dynamic.rule}) fails, by pixel:", state["pixels"])
    ordered = {k: state["vehicles"][k] for k in VEHICLE_ROWS if k in state["vehicles"]}
    by_vehicle = _report("by vehicle:", ordered) if ordered else {}
    leak, missed, total = (int(x) for x in state["leak"])
    print(f"  missed vehicle pixels that would still give colour: {leak:,} of {missed:,} missed "
          f"({100 * leak / max(missed, 1):.1f} %; {100 * leak / max(total, 1):.2f} % of all vehicle pixels)")
    if args.pictures:
        Path(args.pictures).mkdir(parents=True, exist_ok=True)
        worst = sorted(state["worst"], reverse=True)
        cv2.imwrite(str(Path(args.pictures) / "worst_frames.png"),
                    cv2.cvtColor(np.concatenate([row for _, _, row in worst]), cv2.COLOR_RGB2BGR))
        print(f"  the {len(worst)} worst frames ({', '.join(ds.names[i] for _, i, _ in worst)}): "
              f"{Path(args.pictures) / 'worst_frames.png'}")
    print(json.dumps({"benchmark": "dynamic", "dataset": args.dataset, "frames": n, "width": ds.K.width,
                      "height": ds.K.height, "rules": rows, "by_pixel": by_pixel, "by_vehicle": by_vehicle,
                      "missed_px": missed, "leaking_px": leak, "leaking_share_of_vehicle": round(leak / max(total, 1),
                                                                                                 5),
                      "static_depth_ms": round(1000 * state["t_render"] / n, 2),
                      "fields_ms": round(1000 * state["t_fields"] / n, 2),
                      "machine": f"{platform.machine()} {psutil.cpu_count()} cores"}))


if __name__ == "__main__":
    main()

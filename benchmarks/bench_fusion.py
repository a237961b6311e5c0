"""Benchmark: mask + fusion per frame (M_dyn + M_tex into the tile store), against Open3D's TSDF integration.

    .venv/bin/python benchmarks/bench_fusion.py DATASET [--frames 200] [--device auto|cpu|cuda] [--no-tsdf]
        [--max-width PX] [--params FILE] [--rounds 3]

DATASET is an ICPARK-layout sequence with its map (a `parkingtwin sim` output). The frames are decoded first
(decoding is timed apart), then fused one by one through `FrameFuser` as `parkingtwin reconstruct` and the worker do:
static depth D_M, the constraint fields, the vehicle mask, the weights, the LAB sums and the tile accumulators; frames
wider than ``[fusion] max_width_px`` (``--max-width``; 0: never) are binned to it first, inside the timing. The
anchor, Open3D's VoxelBlockGrid (colour), gets the same frames binned exactly as ours (``anchor_vbg.py --bin``) and
runs in a clean process of its own (at 5 cm and 10 cm): inside this one, after ``import parkingtwin``, it ran at half
its speed (60 against 113 ms a frame, demo 640 x 360), which flattered the ratio. Ours and the anchor are interleaved
over ``--rounds`` rounds (load on these machines moves single figures by 3 to 8 times): the median ratio is printed
with its range and the load average before each round. D_M's strided cast
is compared with casting every pixel on every 10th frame (pixels on another patch, depth error). Memory is the
process's RSS at each quarter of the frames, after the decoded frames were loaded. Prints one JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import psutil
import torch

import parkingtwin  # noqa: F401  (first: it sets the OpenMP wait policy before torch and Open3D load)
from parkingtwin.binning import bin_factor, bin_frame
from parkingtwin.datasets import IcparkDataset, known_photometry
from parkingtwin.params import Params, load_params
from parkingtwin.tiles.build import build_geometry
from parkingtwin.tiles.cache import TileCache
from parkingtwin.tiles.fuser import FrameFuser, FrameKnown


def _rss_mb() -> float:
    return psutil.Process().memory_info().rss / 2**20


def _time_fusion(fuser: FrameFuser, frames: list, K, device: str, given: list, robot: str = "bench") -> dict:
    """Mask + fusion of every frame after a warm-up of 5 (the tiles come into the cache); RSS growth by quarter.
    ``given``: per frame, 0.0 where the dataset gives its exposure (its colour comes at the reference), else None
    (estimated, as reconstruct does: :func:`parkingtwin.datasets.known_photometry`)."""
    n = len(frames)
    for i in range(min(5, n)):
        fuser.fuse("warm", i, frames[i].rgb, frames[i].depth, K, frames[i].T_wc, FrameKnown(given[i]))
    base, rss, pixels = _rss_mb(), [], 0
    t = time.perf_counter()
    for i, f in enumerate(frames):
        pixels += fuser.fuse(robot, i, f.rgb, f.depth, K, f.T_wc, FrameKnown(given[i]))["pixels"]
        if (i + 1) % max(1, n // 4) == 0:
            rss.append(round(_rss_mb() - base, 1))
    if device == "cuda":
        torch.cuda.synchronize()
    dt = time.perf_counter() - t
    return {"fusion_fps": round(n / dt, 2), "fusion_ms": round(1000 * dt / n, 2), "pixels_per_frame": pixels // n,
            "rss_growth_mb_per_quarter": rss}


def _time_static_depth(fuser: FrameFuser, frames: list, Kw, stride: int) -> dict:
    """D_M: the strided cast against casting every pixel, on every 10th frame."""
    differ, worst, t_full, t_stride = 0, 0.0, 0.0, 0.0
    patch = np.r_[-1, fuser.rc.face_patch]  # by face + 1
    for f in frames[::10]:
        t = time.perf_counter()
        full = fuser.rc.render(Kw, f.T_wc, 1)
        t_full += time.perf_counter() - t
        t = time.perf_counter()
        r = fuser.rc.render(Kw, f.T_wc, stride)
        t_stride += time.perf_counter() - t
        same = patch[r["face"] + 1] == patch[full["face"] + 1]
        differ += int((~same).sum())
        worst = max(worst, float(abs(r["depth"] - full["depth"])[same].max()))
    m = len(frames[::10])
    return {"static_depth_ms": round(1000 * t_stride / m, 2),
            "static_depth_every_pixel_ms": round(1000 * t_full / m, 2),
            "static_depth_stride": stride, "static_depth_patches_differing": differ / (m * Kw.width * Kw.height),
            "static_depth_max_error_m": worst}


def _anchor(dataset: str, n: int, voxel: float, b: int) -> dict:
    """Open3D's VoxelBlockGrid at ``voxel`` on the same frames binned ``b`` x ``b`` as ours, in a clean process."""
    cmd = [sys.executable, str(Path(__file__).with_name("anchor_vbg.py")), dataset, "--frames", str(n),
           "--voxel", str(voxel), "--bin", str(b)]
    return json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.splitlines()[-1])


def _rounds(fuser: FrameFuser, frames: list, K, given: list, b: int, args: argparse.Namespace) -> dict:
    """Ours and the anchors interleaved over ``args.rounds`` rounds (each round: ours, then VBG 5 cm, then 10 cm,
    unless ``args.no_tsdf``), the machine's load before each; per round the ratio ours / anchor, and its median and
    range."""
    device, dataset, rounds, with_anchor = args.device, args.dataset, max(1, args.rounds), not args.no_tsdf
    per: dict[str, list] = {"fusion_ms": [], "load": [], "tsdf_5cm_ms": [], "tsdf_10cm_ms": []}
    first: dict = {}
    for k in range(rounds):
        per["load"].append(round(os.getloadavg()[0], 2))
        got = _time_fusion(fuser, frames, K, device, given, robot=f"bench{k}")
        first = first or got
        per["fusion_ms"].append(got["fusion_ms"])
        for voxel in (0.05, 0.10) if with_anchor else ():
            per[f"tsdf_{int(round(voxel * 100))}cm_ms"].append(_anchor(dataset, len(frames), voxel, b)["ms"])
    out = {**first, "rounds": rounds, "per_round": per, "fusion_ms": float(np.median(per["fusion_ms"])),
           "fusion_fps": round(1000 / float(np.median(per["fusion_ms"])), 2)}
    for cm in (5, 10) if with_anchor else ():
        ratio = np.array(per[f"tsdf_{cm}cm_ms"]) / np.array(per["fusion_ms"])  # our speed / its: > 1, ours faster
        out |= {f"tsdf_{cm}cm_ms": float(np.median(per[f"tsdf_{cm}cm_ms"])),
                f"ratio_to_tsdf_{cm}cm": round(float(np.median(ratio)), 2),
                f"ratio_to_tsdf_{cm}cm_range": [round(float(ratio.min()), 2), round(float(ratio.max()), 2)]}
        print(f"Open3D VoxelBlockGrid ({cm} cm, colour, the same binned frames, a clean process): median "
              f"{out[f'tsdf_{cm}cm_ms']:.1f} ms a frame; our speed / its x{out[f'ratio_to_tsdf_{cm}cm']:.2f} "
              f"(range {out[f'ratio_to_tsdf_{cm}cm_range'][0]:.2f}-{out[f'ratio_to_tsdf_{cm}cm_range'][1]:.2f} over "
              f"{rounds} rounds; load {per['load']})")
    return out


def _paper_tables_anchor(dataset: str, n: int, out: dict) -> None:
    """paper-tables' baseline: the same integration in a child that imports parkingtwin (its reader, its photometric
    correction) but never runs torch; it should match the clean anchor."""
    from parkingtwin.depth_fusion import fuse_in_clean_process  # after our timing: it loads Open3D here

    with tempfile.TemporaryDirectory() as tmp:
        child = fuse_in_clean_process(dataset, Path(tmp) / "fusion.npz", frames=n)
    out["paper_tables_tsdf_5cm_ms"] = child["integrate_ms_per_frame"]
    print(f"paper-tables' depth fusion (5 cm, full frames, its own process): {child['integrate_ms_per_frame']:.1f} "
          "ms/frame integrating")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    ap.add_argument("--no-tsdf", action="store_true", help="skip the Open3D TSDF anchor")
    ap.add_argument("--max-width", type=int, default=None, help="[fusion] max_width_px (default: the parameters')")
    ap.add_argument("--params", default=None, help="a parameter TOML file (default: the paper's values)")
    ap.add_argument("--rounds", type=int, default=3, help="ours and the anchor interleaved this many times (3)")
    args = ap.parse_args()
    device = ("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device
    ds = IcparkDataset(args.dataset)
    n = min(args.frames, len(ds))
    t = time.perf_counter()
    frames = [ds.frame(i) for i in range(n)]
    decode_ms = 1000 * (time.perf_counter() - t) / n
    params = load_params(args.params) if args.params else Params()
    if args.max_width is not None:
        params = dataclasses.replace(params, fusion=dataclasses.replace(params.fusion, max_width_px=args.max_width))
    b = bin_factor(ds.K.width, params.fusion.max_width_px)
    Kw = bin_frame(frames[0].rgb, frames[0].depth, ds.K, b)[2]  # the camera mask and fusion work with
    out: dict = {"benchmark": "fusion", "dataset": args.dataset, "frames": n, "width": ds.K.width,
                 "height": ds.K.height, "device": device, "max_width_px": params.fusion.max_width_px,
                 "work_width": Kw.width, "work_height": Kw.height, "decode_ms": round(decode_ms, 2),
                 "torch_threads": torch.get_num_threads(),
                 "machine": f"{platform.machine()} {psutil.cpu_count()} cores, "
                            f"{psutil.virtual_memory().total / 2**30:.0f} GiB"}
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        store = build_geometry(Path(args.dataset) / "map.osm", Path(tmp) / "s.zarr", params)[0]
        with TileCache(store, 512, device) as cache:
            fuser = FrameFuser(store, cache, params.dynamic, params.weights, fusion=params.fusion,
                               exposure=params.exposure)
            known = known_photometry(ds)[0]
            given = [0.0 if ds.names[f.index] in known else None for f in frames]
            out |= _rounds(fuser, frames, ds.K, given, b, argparse.Namespace(**{**vars(args), "device": device}))
        out |= _time_static_depth(fuser, frames, Kw, params.dynamic.static_depth_stride)
    print(f"D_M: {out['static_depth_ms']:.1f} ms (stride {out['static_depth_stride']}) vs "
          f"{out['static_depth_every_pixel_ms']:.1f} ms casting every pixel; patches differing "
          f"{out['static_depth_patches_differing']:.2e}, depth within {out['static_depth_max_error_m'] * 1000:.3f} mm")
    print(f"mask + fusion: {out['fusion_fps']:.2f} frames/s ({out['fusion_ms']:.1f} ms/frame) at {ds.K.width} x "
          f"{ds.K.height} (worked at {Kw.width} x {Kw.height}) on {device}; decoding apart {decode_ms:.1f} ms/frame; "
          f"RSS growth per quarter {out['rss_growth_mb_per_quarter']} MB")
    if not args.no_tsdf:
        _paper_tables_anchor(args.dataset, n, out)
    print(json.dumps(out))


if __name__ == "__main__":
    main()

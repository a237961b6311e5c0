"""Offline batch reconstruction: every frame of a dataset fused into the tile store (``tiles/fuser.py`` fuses one
frame; the service's worker uses the same), with the vehicle-mask and residue figures scored against GT where the
dataset has it."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import psutil
import shapely
from tqdm import tqdm

from ..binning import unbin_mask
from ..datasets import IcparkDataset
from ..eval.metrics import mask_scores
from ..eval.residue import texel_residue, vehicle_footprints
from ..occupancy import OccupancyTracker
from ..params import Params, to_dict
from .cache import TileCache
from .fuser import FrameFuser
from .store import TileStore

__all__ = ["MaskStats", "reconstruct", "FRAME_NS"]

FRAME_NS = 33_333_333  # a dataset without time stamps is taken as 30 frames/s


@dataclass
class MaskStats:
    tp: int = 0
    fp: int = 0
    fn: int = 0

    def add(self, mask: np.ndarray, gt: np.ndarray) -> None:
        self.tp += int((mask & gt).sum())
        self.fp += int((mask & ~gt).sum())
        self.fn += int((~mask & gt).sum())

    def scores(self) -> dict[str, float]:
        return mask_scores(self.tp, self.fp, self.fn)


def _texel_residue(store: TileStore, vehicle_floor: dict, scene: dict) -> float | None:
    """The share of the observed floor texels inside the cars' footprints that took most of their weight from
    vehicle pixels (:func:`parkingtwin.eval.residue.texel_residue`); None without footprints or observed texels."""
    feet = vehicle_footprints(scene)
    if feet is None:
        return None
    n, texel, S = store.floor_n, store.attrs["params"]["geometry"]["floor_texel_m"], store.grid.size_m
    centres = (np.arange(n) + 0.5) * texel
    residue = seen = 0
    for key in store.tiles:
        x0, y0 = key[0] * S, key[1] * S
        if not feet.intersects(shapely.box(x0, y0, x0 + S, y0 + S)):
            continue
        X, Y = np.meshgrid(x0 + centres, y0 + centres)  # flat index v * n + u, as in SampleIndex
        inside = shapely.contains_xy(feet, X.reshape(-1), Y.reshape(-1))
        w = store.load_state(key).floor[0].numpy()  # channel ``w``
        r, s = texel_residue(w, vehicle_floor.get(key, np.zeros(n * n)), inside)
        residue, seen = residue + r, seen + s
    return round(residue / seen, 5) if seen else None


def reconstruct(dataset: str | Path, store: TileStore, config: str = "C", blind: bool = False, cache_mb: float = 512,
                device: str = "cpu", progress: bool = False, robot: str = "dataset", frames: range | None = None,
                params: Params = Params()) -> dict:
    """Fuse every frame of an ICPARK-layout dataset into ``store``; returns figures (mask IoU when GT exists)."""
    ds = IcparkDataset(dataset, camera_height_m=params.dataset.camera_height_m, level=params.dataset.level_camera,
                       photometric=params.dataset.photometric)
    stats = MaskStats()
    gt_dir = Path(dataset) / "gt" / "mask"
    t0 = time.perf_counter()
    fuse_s, decode_s, pixels, weight, vehicle_weight, vehicle_floor = 0.0, 0.0, 0, 0.0, 0.0, {}
    peak, occ_s = 0.0, 0.0
    occupancy = OccupancyTracker(store.spaces(), params.occupancy, history=True)
    occupancy.load(*store.read_occupancy())
    with TileCache(store, cache_mb, device) as cache:
        fuser = FrameFuser(store, cache, params.dynamic, params.weights, blind=blind, fusion=params.fusion)
        bar = tqdm(frames or range(len(ds)), desc="fuse", unit="frame", disable=not progress)
        for i in bar:
            t = time.perf_counter()
            fr = ds.frame(i)
            decode_s += time.perf_counter() - t
            gt_path = gt_dir / f"{ds.names[i]}.png"
            gt = cv2.imread(str(gt_path), cv2.IMREAD_UNCHANGED) > 0 if gt_path.exists() else None  # scoring only
            t = time.perf_counter()
            out = fuser.fuse(robot, i, fr.rgb, fr.depth, ds.K, fr.T_wc, gt_mask=gt)
            fuse_s += time.perf_counter() - t
            t = time.perf_counter()
            occupancy.observe(out["K"], fr.T_wc, out["depth"], out["model_depth"], out["mask"], i * FRAME_NS, f"{robot}#{i}")
            occ_s += time.perf_counter() - t
            pixels += out["pixels"]
            weight += out["weight"]
            if gt is not None:
                stats.add(unbin_mask(out["mask"], out["bin"], gt.shape), gt)
                vehicle_weight += out["vehicle_weight"]
                for key, (flat, w) in out["vehicle_floor"].items():
                    vehicle_floor[key] = vehicle_floor.get(key, 0) + np.bincount(flat, w, minlength=store.floor_n ** 2)
            if progress:
                bar.set_postfix(fps=f"{(bar.n + 1) / max(fuse_s, 1e-9):.1f}", tiles=out["tiles"], refresh=False)
            peak = max(peak, psutil.Process().memory_info().rss / 2**20)
    store.write_occupancy(occupancy.snapshot(), occupancy.changes, occupancy.history)
    scene = Path(dataset) / "gt" / "scene.json"
    residue = _texel_residue(store, vehicle_floor, json.loads(scene.read_text())) if scene.exists() else None
    n = len(frames or range(len(ds)))
    m = stats.scores()
    result = {"frames": n, "config": config, "blind": blind, "mask_iou": round(m["iou"], 4) if stats.tp + stats.fn else None,
              "mask_precision": round(m["precision"], 4), "mask_recall": round(m["recall"], 4),
              # the share of the fused colour weight that came from vehicle pixels (by the GT masks)
              "vehicle_weight_share": round(vehicle_weight / max(weight, 1e-12), 5) if stats.tp + stats.fn else None,
              "vehicle_residue": residue,
              "fuse_fps": round(n / max(fuse_s, 1e-9), 2), "decode_ms": round(1000 * decode_s / max(n, 1), 2),
              "occupancy_ms": round(1000 * occ_s / max(n, 1), 2), "occupancy": occupancy.counts_by_state(),
              "pixels_per_frame": int(pixels / max(n, 1)), "seconds": round(time.perf_counter() - t0, 2),
              "peak_rss_mb": round(peak, 1), "params": {k: to_dict(params)[k] for k in ("dataset", "dynamic", "weights", "fusion", "occupancy")}}
    store.root.attrs["reconstruct"] = result
    store.attrs["reconstruct"] = result  # the open store's view of its attributes, for an evaluation that follows
    return result

"""Fusing frames into the tile store (M_dyn + M_tex), offline over a dataset or one frame at a time for the service.

Fusion is pixel-driven: each pixel's ray meets the static model (D_M) at one surface sample, so a frame's cost is
bounded by its pixels, not by the lot. Pixels on vehicles (the mask and a guard band round it), off the model, or whose
depth disagrees with the model (something the mask missed; for a depth hole, its neighbours' mean depth) give no colour.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import psutil
import shapely
import torch
from tqdm import tqdm

from ..camera import Intrinsics
from ..datasets import IcparkDataset
from ..dynamic import DynamicParams, constraint_fields, vehicle_mask
from ..eval.metrics import mask_scores
from ..eval.residue import texel_residue, vehicle_footprints
from ..fusion import FusionParams, WeightParams, colour_pixels, frame_weights, observation_sums
from ..geometry import Surface
from ..geometry.raycast import StaticRaycaster
from ..occupancy import OccupancyTracker
from ..params import Params, to_dict
from .cache import TileCache
from .store import TileStore

__all__ = ["SampleIndex", "FrameFuser", "MaskStats", "reconstruct", "FRAME_NS"]

FRAME_NS = 33_333_333  # a dataset without time stamps is taken as 30 frames/s


class SampleIndex:
    """Which surface sample a point on the static model is: the texel addressing shared by fusion and rendering."""

    def __init__(self, store: TileStore, rc: StaticRaycaster | None = None) -> None:
        self.store = store
        self.rc = rc or StaticRaycaster({t: store.mesh(t) for t in store.tiles})
        S = store.grid.size_m
        g = store.attrs["params"]["geometry"]
        self.n, self.texel, self.H = store.floor_n, g["floor_texel_m"], g["storey_height_m"]
        self.origin = np.array([[k[0] * S, k[1] * S] for k in self.rc.keys], np.float64)
        self.walls, self.cols, self.start, self.rows = [], [], [], 1
        for k in self.rc.keys:
            s = store.samples(k)
            self.walls.append(s.walls)
            self.cols.append(s.wall_columns)
            self.start.append(np.cumsum(s.wall_columns) - s.wall_columns)
            self.rows = s.wall_rows

    def __call__(self, P: np.ndarray, face: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points (M, 3) on faces (M,) -> tile index into ``rc.keys`` (M,), flat sample index (M,), is_floor (M,).

        Faces that carry no samples (tops, outer faces) get index 0 and is_floor False with ``surface`` not WALL;
        callers keep floor and wall faces only.
        """
        tile = self.rc.face_tile[face]
        surf = self.rc.face_surface[face]
        is_floor = surf == Surface.FLOOR
        flat = np.zeros(len(P), np.int64)
        fl = np.flatnonzero(is_floor)
        uv = np.clip(((P[fl, :2] - self.origin[tile[fl]]) / self.texel).astype(np.int64), 0, self.n - 1)
        flat[fl] = uv[:, 1] * self.n + uv[:, 0]
        wall = np.flatnonzero(surf == Surface.WALL)
        for t in np.unique(tile[wall]):
            sel = wall[tile[wall] == t]
            seg = self.rc.face_segment[face[sel]]
            a, b = self.walls[t][seg, 0], self.walls[t][seg, 1]
            L = np.maximum(np.linalg.norm(b - a, axis=1), 1e-9)
            s = ((P[sel, :2] - a) * (b - a)).sum(1) / L
            col = np.clip((s / L * self.cols[t][seg]).astype(np.int64), 0, self.cols[t][seg] - 1)
            row = np.clip((P[sel, 2] / self.H * self.rows).astype(np.int64), 0, self.rows - 1)
            flat[sel] = (self.start[t][seg] + col) * self.rows + row
        return tile, flat, is_floor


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


@dataclass
class FrameFuser:
    """Turns one RGB-D frame into per-tile observations and fuses them through a :class:`TileCache`."""

    store: TileStore
    cache: TileCache
    dynamic: DynamicParams = field(default_factory=DynamicParams)
    weights: WeightParams = field(default_factory=WeightParams)
    blind: bool = False  # no vehicle filter (the blind baseline)
    fusion: FusionParams = field(default_factory=FusionParams)

    def __post_init__(self) -> None:
        self.index = SampleIndex(self.store)
        self.rc = self.index.rc

    def fuse(self, robot: str, seq: int, rgb: np.ndarray, depth: np.ndarray, K: Intrinsics, T_wc: np.ndarray,
             gt_mask: np.ndarray | None = None) -> dict:
        """Fuse one frame. rgb: (H, W, 3) uint8; depth: (H, W) float32 metres (0 invalid).

        Returns the vehicle mask (H, W) bool, the model depth D_M (H, W) float32 metres, the pixels fused, the
        tiles the frame fused into (``fused``) or had fused already (``replayed``: a frame sent again), and the
        fusion weight given (``weight``); with a GT vehicle mask (H, W) bool, how much of it came from vehicle pixels
        (``vehicle_weight``) and where on the floor that went (``vehicle_floor``: tile -> (flat texels, weights)).
        """
        r = self.rc.render(K, T_wc, self.dynamic.static_depth_stride)
        dm, face = r["depth"], r["face"]
        if self.blind:
            mask = np.zeros(depth.shape, bool)
        else:
            mask = vehicle_mask(constraint_fields(depth, dm, K, T_wc, self.dynamic), self.dynamic)
        surf = np.where(face >= 0, self.rc.face_surface[np.maximum(face, 0)], 255)
        use = (surf == Surface.FLOOR) | (surf == Surface.WALL)
        use &= (dm > 0) if self.blind else colour_pixels(depth, dm, mask, self.fusion, self.dynamic.dilate_px)
        idx = np.flatnonzero(use.reshape(-1))
        P = T_wc[:3, 3].astype(np.float32) + r["directions"][idx] * dm.reshape(-1)[idx, None]
        f = face.reshape(-1)[idx]
        w = frame_weights(rgb, depth, dm, P, self.rc.face_normal[f], T_wc[:3, 3], idx // K.width, idx % K.width,
                          self.weights)
        colour = torch.from_numpy(rgb.reshape(-1, 3)[idx]).float() / 255.0
        keep = (w > 0).numpy()
        weight = float(w.sum())
        on_vehicle = gt_mask.reshape(-1)[idx] if gt_mask is not None else None
        vehicle_weight = float(w[torch.from_numpy(on_vehicle)].sum()) if gt_mask is not None else None
        sums = observation_sums(colour[keep], w[keep], self.fusion)
        P, f = P[keep], f[keep]
        tile, flat, is_floor = self.index(P, f)
        # one stable sort by (tile, wall/floor) makes each tile's floor and wall observations contiguous runs
        run = tile.astype(np.int32) * 2 + ~is_floor
        order = np.argsort(run, kind="stable")
        run = run[order]
        cuts = np.flatnonzero(np.diff(run)) + 1
        runs = dict(zip(run[np.r_[0, cuts]].tolist(), np.split(order, cuts))) if len(order) else {}
        flat_t, fused, replayed, vehicle_floor = torch.from_numpy(flat), [], [], {}
        if gt_mask is not None:  # scoring only: which floor texels took vehicle colour, and how much
            on_vehicle, wv = on_vehicle[keep], w[keep].numpy()
        for t in sorted({k // 2 for k in runs}):
            fl, wl = (runs.get(2 * t + j, np.zeros(0, np.int64)) for j in (0, 1))
            key = self.rc.keys[t]
            ft, wt = torch.from_numpy(fl), torch.from_numpy(wl)
            new = self.cache.fuse(key, robot, seq, flat_t[ft], sums[ft], flat_t[wt], sums[wt])
            (fused if new else replayed).append(key)
            if gt_mask is not None and on_vehicle[fl].any():
                v = fl[on_vehicle[fl]]
                vehicle_floor[key] = (flat[v], wv[v])
        return {"mask": mask, "model_depth": dm, "pixels": int(len(P)), "tiles": len(fused) + len(replayed),
                "fused": fused, "replayed": replayed, "weight": weight, "vehicle_weight": vehicle_weight,
                "vehicle_floor": vehicle_floor}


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
            occupancy.observe(ds.K, fr.T_wc, fr.depth, out["model_depth"], out["mask"], i * FRAME_NS, f"{robot}#{i}")
            occ_s += time.perf_counter() - t
            pixels += out["pixels"]
            weight += out["weight"]
            if gt is not None:
                stats.add(out["mask"], gt)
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

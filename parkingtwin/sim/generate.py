"""``parkingtwin sim``: a synthetic RGB-D sequence with ground truth from any floor plan."""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
import warnings
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..camera import Intrinsics, yaw_pose
from ..osm import read_floorplan
from ..params import MapParams
from ..photometric import write_photometric
from .dataset import DatasetWriter, contact_sheet
from .lot import write_lot_osm
from .materials import FloorAlbedo
from .presets import PRESETS, SimPreset
from .render import LightParams, Renderer, SensorParams
from .scene import build_static_scene, lamp_grid, place_vehicles
from .trajectory import lane_route, resample

__all__ = ["generate", "ICPARK_MAP"]

ICPARK_MAP = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "ICPARK.osm"


def _pose_noise(poses: list[np.ndarray], rng: np.random.Generator) -> list[np.ndarray]:
    """Odometry-like drift: a random walk in x, y (1 cm per metre) and yaw (0.05 deg per metre)."""
    out, drift, yaw = [], np.zeros(2), 0.0
    for k, T in enumerate(poses):
        if k:
            step = np.linalg.norm(T[:2, 3] - poses[k - 1][:2, 3])
            drift += rng.normal(0, 0.01 * np.sqrt(max(step, 1e-9)), 2)
            yaw += rng.normal(0, np.radians(0.05) * np.sqrt(max(step, 1e-9)))
        R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        N = T.copy()
        N[:3, :3] = R @ T[:3, :3]
        N[:2, 3] += drift
        out.append(N)
    return out


def generate(preset: str | SimPreset, out: str | Path, seed: int = 0, osm: str | Path | None = None,
             map_params: MapParams = MapParams(), width: int | None = None, height: int | None = None,
             frames: int | None = None, pose_noise: bool | None = None, progress: bool = False) -> dict:
    """Render a sequence and its ground truth into ``out``; returns the summary (also in ``out/summary.json``)."""
    t0 = time.perf_counter()
    p = PRESETS[preset] if isinstance(preset, str) else preset
    p = dataclasses.replace(p, width=width or p.width, height=height or p.height, frames=frames or p.frames,
                            pose_noise=p.pose_noise if pose_noise is None else pose_noise)
    out = Path(out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    if osm is None and p.use_icpark and ICPARK_MAP.exists():
        osm = ICPARK_MAP
    if osm is None:
        map_path = write_lot_osm(p.lot, out / "map.osm")
    else:
        map_path = out / ("map" + Path(osm).suffix)
        shutil.copyfile(osm, map_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plan = read_floorplan(map_path, map_params)

    rng = np.random.default_rng([seed, 1])
    step = p.speed_kmh / 3.6 / p.fps
    xy, yaw = resample(lane_route(plan), step, p.frames)
    n = len(xy)
    K = Intrinsics.zed(p.width, p.height)
    pitch = np.radians(4.0)
    poses = [yaw_pose(xy[k], yaw[k], p.camera_height_m, pitch) for k in range(n)]
    written = _pose_noise(poses, np.random.default_rng([seed, 2])) if p.pose_noise else poses
    scene = build_static_scene(plan, 3.0, rng, p.map_error_m, p.curbs)
    vehicles = place_vehicles(plan, xy, yaw, n, p.occupancy, rng, p.moving_share)
    lamps = lamp_grid(plan, rng)
    floor = FloorAlbedo(plan, seed, yellow_lines=bool(rng.random() < 0.3))
    light = LightParams(highlights=p.highlights)
    renderer = Renderer(scene, lamps, floor, seed, xy[0], light, SensorParams())
    writer = DatasetWriter(out, K, written[0])

    shares, evs, errs, samples = [], [], [], []
    sample_at = set(np.linspace(0, n - 1, 6).astype(int).tolist())
    best = (-1.0, None)
    for k in tqdm(range(n), desc="sim", unit="frame", disable=not progress):
        r = renderer.render(K, poses[k], k, vehicles, np.random.default_rng([seed, 100 + k]))
        writer.frame(k, written[k], poses[k], r)
        shares.append(float(r["mask"].mean()))
        evs.append(r["ev"])
        d, z = r["depth_mm"].astype(np.float32) / 1000.0, r["depth_true"]
        band = (z > 9.5) & (z < 10.5) & (d > 0)
        if band.any():
            errs.append((d - z)[band])
        if k in sample_at:
            samples.append((k, r))
        if shares[-1] > best[0]:
            best = (shares[-1], (k, r))
    if best[1] is not None and best[1][0] not in sample_at:
        samples.append(best[1])
        samples.sort(key=lambda s: s[0])
    # held-out views: 0.5 m to the left of the route and turned 10 deg, the static scene under reference light
    evals = []
    for j, k in enumerate(range(p.eval_every // 2, n, p.eval_every)):
        left = np.array([-np.sin(yaw[k]), np.cos(yaw[k])])
        T = yaw_pose(xy[k] + 0.5 * left, yaw[k] + np.radians(10.0), p.camera_height_m, pitch)
        r = renderer.render(K, T, k, [], np.random.default_rng([seed, 10_000 + j]))
        writer.eval_view(j, T, r["static_rgb"], r["depth_true"])
        evals.append({"index": j, "near_frame": k})
    sheet = contact_sheet(samples, out / "contact_sheet.png")
    e = np.concatenate(errs) if errs else np.zeros(1)
    sigma10 = float(1.4826 * np.median(np.abs(e - np.median(e))))
    seconds = time.perf_counter() - t0
    summary = {
        "preset": p.name, "seed": seed, "map": str(osm) if osm else "generated", "frames": n, "width": p.width,
        "height": p.height, "fps": p.fps, "vehicle_share_mean": round(float(np.mean(shares)), 4),
        "vehicle_share_max": round(float(np.max(shares)), 4), "exposure_span_ev": round(float(np.ptp(evs)), 3),
        "depth_sigma_10m": round(sigma10, 4), "vehicles": len(vehicles), "eval_views": len(evals),
        "route_m": round(float(step * (n - 1)), 2), "seconds": round(seconds, 2),
        "frames_per_s": round(n / seconds, 3), "contact_sheet": str(sheet),
    }
    # the camera's photometric calibration, as a driver reports exposure and a calibration gives the vignette
    write_photometric(out, {f"{k:04d}": ev - light.reference_ev for k, ev in enumerate(evs)}, renderer.vignette(K.height, K.width))
    writer.scene_json({
        "seed": seed, "preset": dataclasses.asdict(p), "map": map_path.name, "profile": plan.profile, "level": plan.level,
        "intrinsics": dataclasses.asdict(K), "vehicles": [v.to_json() for v in vehicles],
        "lamps": [[round(l.x, 3), round(l.y, 3), l.on] for l in lamps], "entrance_xy": np.round(xy[0], 3).tolist(),
        "light": dataclasses.asdict(light), "sensor": dataclasses.asdict(renderer.sensor), "eval": evals,
        "exposure_ev": [round(v, 4) for v in evs], "vehicle_share": [round(v, 4) for v in shares],
        "pose_noise": p.pose_noise,
    })
    # the summary is written without timings so that a dataset is the same byte for byte for the same seed
    stored = {k: v for k, v in summary.items() if k not in ("seconds", "frames_per_s")}
    stored["contact_sheet"] = sheet.name
    (out / "summary.json").write_text(json.dumps(stored, indent=1, sort_keys=True))
    return summary

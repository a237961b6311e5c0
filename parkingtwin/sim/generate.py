"""``parkingtwin sim``: a synthetic RGB-D sequence with ground truth from any floor plan.

Frames are independent given the seed (each has its own random stream), so they are rendered by a pool of processes,
each of which builds the same world from the seed and writes the frames it renders; the bytes do not depend on how
many processes made them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import time
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np
import shapely
from tqdm import tqdm

from ..camera import Intrinsics, intrinsics_fault, yaw_pose
from ..datasets import WRITING
from ..errors import InputError
from ..memory import set_mmap_threshold
from ..osm import read_floorplan
from ..params import MapParams
from ..photometric import write_photometric
from .dataset import DatasetWriter, contact_sheet
from .lot import write_lot_osm
from .materials import FloorAlbedo
from .odometry import Drift, drift_figures, drifting_poses
from .presets import PRESETS, SimPreset
from .render import LightParams, Renderer, RenderOptions, SensorParams
from .scene import Vehicle, build_static_scene, lamp_grid, place_vehicles
from .trajectory import lane_route, read_tum, resample

__all__ = ["DATA_DIR", "ICPARK_MAP", "SimOptions", "generate"]

# the data folder: PARKINGTWIN_DATA, else ``shared/data`` beside the checkout (the real maps are read from there,
# never copied in)
DATA_DIR = Path(os.environ.get("PARKINGTWIN_DATA", Path(__file__).resolve().parents[2].parent / "shared" / "data"))
ICPARK_MAP = DATA_DIR / "ICPARK.osm"
_TASKS_PER_WORKER = 4  # contiguous runs of frames per process: neighbouring frames share floor tiles and lightmaps
_POOL_MIN_PIXELS = 30_000_000  # below this many pixels in all, one process (a pool costs a few seconds to start)


def _followed(poses: list[np.ndarray], plan, source: str) -> list[np.ndarray]:
    """A recorded trajectory's poses, checked to lie over the floor (a trajectory in another frame is an error)."""
    xy = np.array([T[:2, 3] for T in poses])
    inside = shapely.contains_xy(plan.free.buffer(0.5), xy[:, 0], xy[:, 1])
    if inside.mean() < 0.9:
        raise InputError(source, f"{int((~inside).sum())} of its {len(poses)} poses are off the floor's free space "
                         f"(the floor spans x {plan.free.bounds[0]:.1f}..{plan.free.bounds[2]:.1f}, y "
                         f"{plan.free.bounds[1]:.1f}..{plan.free.bounds[3]:.1f} m)",
                         "give the camera's poses in the floor's world frame (`parkingtwin geometry` shows it)")
    return poses


@dataclass
class _World:
    """Everything a sequence is made of, the same for the same seed in every process."""

    preset: SimPreset
    plan: object
    K: Intrinsics
    poses: list[np.ndarray]  # true T_wc per frame
    written: list[np.ndarray]  # what the pose files say (an odometry's, drifting: parkingtwin.sim.odometry)
    eval_poses: list[tuple[int, np.ndarray]]  # (near frame, T_wc) of the held-out views
    vehicles: list[Vehicle]
    lamps: list
    light: LightParams
    renderer: Renderer
    step_m: float


def _world(p: SimPreset, map_path: Path, seed: int, map_params: MapParams, threads: int) -> _World:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plan = read_floorplan(map_path, map_params)
    rng = np.random.default_rng([seed, 1])
    K = Intrinsics.zed(p.width, p.height)
    pitch = np.radians(4.0)
    if p.trajectory:
        poses = _followed(read_tum(p.trajectory)[: p.frames], plan, p.trajectory)
        xy = np.array([T[:2, 3] for T in poses])
        yaw = np.unwrap([np.arctan2(T[1, 2], T[0, 2]) for T in poses])
        n = len(poses)
        step = float(np.linalg.norm(np.diff(xy, axis=0), axis=1).mean())
    else:
        step = p.speed_kmh / 3.6 / p.fps
        xy, yaw = resample(lane_route(plan), step, p.frames)
        n = len(xy)
        poses = [yaw_pose(xy[k], yaw[k], p.camera_height_m, pitch) for k in range(n)]
    written = drifting_poses(poses, p.pose_noise, np.random.default_rng([seed, 2]))
    scene = build_static_scene(plan, 3.0, rng, p.map_error_m, p.curbs)
    vehicles = place_vehicles(plan, xy, yaw, n, p.occupancy, rng, p.moving_share)
    lamps = lamp_grid(plan, rng)
    floor = FloorAlbedo(plan, seed, yellow_lines=bool(rng.random() < 0.3))
    light = LightParams(highlights=p.highlights)
    options = RenderOptions(light, SensorParams(), threads=threads)
    renderer = Renderer(scene, lamps, floor, seed, xy[0], vehicles, options)
    # held-out views: 0.5 m to the left of the route and turned 10 deg, the static scene under reference light
    evals = []
    for k in range(p.eval_every // 2, n, p.eval_every):
        left = np.array([-np.sin(yaw[k]), np.cos(yaw[k])])
        evals.append((k, yaw_pose(xy[k] + 0.5 * left, yaw[k] + np.radians(10.0), p.camera_height_m, pitch)))
    return _World(p, plan, K, poses, written, evals, vehicles, lamps, light, renderer, step)


_W: _World | None = None  # the world of a pool process
_OUT: Path | None = None


def _init(p: SimPreset, map_path: Path, seed: int, map_params: MapParams, out: Path, threads: int) -> None:
    global _W, _OUT
    cv2.setNumThreads(1)
    set_mmap_threshold(256 << 20, 512 << 20)  # a frame's temporaries from the heap, not faulted in afresh
    _W, _OUT = _world(p, map_path, seed, map_params, threads), out


def _frames(frames: list[int], seed: int, keep: tuple[int, ...] = ()) -> list[dict]:
    """Render and write ``frames``; per frame its figures, and the images of the frames in ``keep``."""
    w = _W
    writer = DatasetWriter(_OUT, w.written[0])
    out = []
    for k in frames:
        r = w.renderer.render(w.K, w.poses[k], k, np.random.default_rng([seed, 100 + k]))
        writer.frame(k, w.written[k], w.poses[k], r)
        d, z = r["depth_mm"].astype(np.float32) / 1000.0, r["depth_true"]
        band = (z > 9.5) & (z < 10.5) & (d > 0)
        out.append({"frame": k, "share": float(r["mask"].mean()), "ev": r["ev"], "err": (d - z)[band][::4],
                    "images": r if k in keep else None})
    return out


def _evals(views: list[int], seed: int) -> int:
    w = _W
    writer = DatasetWriter(_OUT, w.written[0])
    for j in views:
        k, T = w.eval_poses[j]
        r = w.renderer.render(w.K, T, k, np.random.default_rng([seed, 10_000 + j]), with_vehicles=False)
        writer.eval_view(j, T, r["static_rgb"], r["depth_true"])
    return len(views)


class _Local:
    """The pool's interface, in this process (its world is the caller's)."""

    def __init__(self, world: _World, out: Path) -> None:
        global _W, _OUT
        _W, _OUT = world, out
        set_mmap_threshold(256 << 20, 512 << 20)

    def submit(self, fn, *args):
        from concurrent.futures import Future

        f: Future = Future()
        f.set_result(fn(*args))
        return f

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass


def _completed(pool, tasks: list[tuple]):
    """The results of ``tasks`` ((function, args) each) as they complete: in the pool's processes, or here one at a
    time as they are asked for (so that a progress bar moves with the frames, not after all of them)."""
    if isinstance(pool, _Local):
        return (fn(*args) for fn, args in tasks)
    return (job.result() for job in as_completed([pool.submit(fn, *args) for fn, args in tasks]))


def _prepare(p: SimPreset, out: Path, osm: str | Path | None) -> tuple[Path, str | Path | None]:
    """A clean ``out`` with the sequence's map in it (the ICPARK map, a copy of ``osm``, or a generated lot)."""
    if osm is None and p.use_icpark:
        if not ICPARK_MAP.exists():  # (this preset once rendered a generated lot instead, and said so only in a file)
            raise InputError(ICPARK_MAP, f"preset {p.name!r} renders the ICPARK floor, whose map is not there",
                             "pass --osm ICPARK.osm, or set PARKINGTWIN_DATA to the folder that holds it")
        osm = ICPARK_MAP
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    # readers refuse the folder until the summary is written (parkingtwin.datasets.WRITING)
    started = time.strftime("%Y-%m-%d %H:%M:%S")
    (out / WRITING).write_text(f"by parkingtwin sim, process {os.getpid()}, started {started}\n")
    if osm is None:
        return write_lot_osm(p.lot, out / "map.osm"), None
    map_path = out / ("map" + Path(osm).suffix)
    shutil.copyfile(osm, map_path)
    return map_path, osm


def _render_all(w, p: SimPreset, map_path: Path, seed: int, map_params: MapParams, out: Path, workers: int,
                progress: bool) -> tuple[dict[int, dict], list]:
    """Every frame and held-out view rendered (in ``workers`` processes); per-frame stats and contact-sheet samples."""
    n = len(w.poses)
    sample_at = tuple(sorted(set(np.linspace(0, n - 1, 6).astype(int).tolist())))
    init = (p, map_path, seed, map_params, out, 1 if workers > 1 else 0)
    pool = (ProcessPoolExecutor(workers, get_context("spawn"), initializer=_init, initargs=init) if workers > 1
            else _Local(w, out))
    stats: dict[int, dict] = {}
    with pool:
        chunk = max(8, -(-n // (workers * _TASKS_PER_WORKER)))
        tasks = [(_frames, (list(range(a, min(a + chunk, n))), seed, sample_at)) for a in range(0, n, chunk)]
        views = list(range(len(w.eval_poses)))
        chunk = max(1, -(-len(views) // workers))
        tasks += [(_evals, (views[a: a + chunk], seed)) for a in range(0, len(views), chunk)]
        with tqdm(total=n + len(views), desc="sim", unit="frame", disable=not progress) as bar:
            for r in _completed(pool, tasks):
                for s in r if isinstance(r, list) else ():
                    stats[s["frame"]] = s
                bar.update(len(r) if isinstance(r, list) else r)
        best = int(np.argmax([stats[k]["share"] for k in range(n)]))
        samples = [(k, stats[k]["images"]) for k in sample_at]
        if best not in sample_at:  # the frame most covered by vehicles, rendered again for the contact sheet
            samples.append((best, pool.submit(_frames, [best], seed, (best,)).result()[0]["images"]))
            samples.sort(key=lambda s: s[0])
    return stats, samples


def _scene_json(w, p: SimPreset, seed: int, map_path: Path, evs: list[float], shares: np.ndarray) -> dict:
    """The ground truth of the scene (``gt/scene.json``)."""
    plan = w.plan
    return {"seed": seed, "preset": dataclasses.asdict(p), "map": map_path.name, "profile": plan.profile,
            "level": plan.level, "intrinsics": dataclasses.asdict(w.K), "vehicles": [v.to_json() for v in w.vehicles],
            "lamps": [[round(lamp.x, 3), round(lamp.y, 3), lamp.on] for lamp in w.lamps],
            "entrance_xy": np.round(w.poses[0][:2, 3], 3).tolist(), "light": dataclasses.asdict(w.light),
            "sensor": dataclasses.asdict(w.renderer.sensor),
            "eval": [{"index": j, "near_frame": k} for j, (k, _) in enumerate(w.eval_poses)],
            "exposure_ev": [round(v, 4) for v in evs], "vehicle_share": [round(v, 4) for v in shares.tolist()],
            "pose_noise": str(p.pose_noise)}


@dataclass(frozen=True)
class SimOptions:
    """What a sim run changes of its preset: the map (``osm``: a file, None: the preset's; ``map_params`` to read
    it), the camera's ``width`` and ``height`` (None: the preset's), the odometry's ``pose_noise`` model (None: the
    preset's), a ``trajectory`` (a TUM file of camera poses to follow, every one of them unless ``frames``, not the
    lanes); ``workers``: processes rendering frames (0: one per core for a long sequence, else this process alone);
    ``progress``: a bar."""

    osm: str | Path | None = None
    map_params: MapParams = MapParams()
    width: int | None = None
    height: int | None = None
    pose_noise: str | None = None
    trajectory: str | Path | None = None
    workers: int = 0
    progress: bool = False


def generate(preset: str | SimPreset, out: str | Path, seed: int = 0, frames: int | None = None,
             options: SimOptions = SimOptions()) -> dict:
    """Render a sequence of ``frames`` (None: the preset's) and its ground truth into ``out``, as ``options`` say;
    returns the summary (also in ``out/summary.json``)."""
    o = options
    osm, map_params, width, height, pose_noise = o.osm, o.map_params, o.width, o.height, o.pose_noise
    progress, workers, trajectory = o.progress, o.workers, o.trajectory
    t0 = time.perf_counter()
    p = PRESETS[preset] if isinstance(preset, str) else preset
    if trajectory is not None:
        p = dataclasses.replace(p, trajectory=str(Path(trajectory).resolve()), frames=frames)
    p = dataclasses.replace(p, width=width or p.width, height=height or p.height, frames=frames or p.frames,
                            pose_noise=Drift(p.pose_noise if pose_noise is None else pose_noise))
    K = Intrinsics.zed(p.width, p.height)
    fault = intrinsics_fault(K.fx, K.fy, K.cx, K.cy, K.width, K.height)
    if fault is not None:  # (checked before anything is written: a reader would refuse the sequence afterwards)
        raise InputError("--width/--height", f"{p.width} x {p.height} is no camera: {fault} (the sim's camera has "
                         "square pixels and a 90 deg horizontal field of view)", "give a width and height nearer 16:9")
    out = Path(out)
    map_path, osm = _prepare(p, out, osm)
    w = _world(p, map_path, seed, map_params, threads=0)
    n = len(w.poses)
    if workers <= 0:
        workers = (os.cpu_count() or 1) if n * p.width * p.height >= _POOL_MIN_PIXELS else 1
    DatasetWriter.create(out, w.K, w.written[0])
    stats, samples = _render_all(w, p, map_path, seed, map_params, out, workers, progress)
    shares = np.array([stats[k]["share"] for k in range(n)])
    evs = [stats[k]["ev"] for k in range(n)]
    sheet = contact_sheet(samples, out / "contact_sheet.png")
    errs = [stats[k]["err"] for k in range(n) if len(stats[k]["err"])]
    e = np.concatenate(errs) if errs else np.zeros(1)
    sigma10 = float(1.4826 * np.median(np.abs(e - np.median(e))))
    seconds = time.perf_counter() - t0
    summary = {
        "preset": p.name, "seed": seed, "map": str(osm) if osm else "generated", "frames": n, "width": p.width,
        "height": p.height, "fps": p.fps, "vehicle_share_mean": round(float(np.mean(shares)), 4),
        "vehicle_share_max": round(float(np.max(shares)), 4), "exposure_span_ev": round(float(np.ptp(evs)), 3),
        "depth_sigma_10m": round(sigma10, 4), "vehicles": len(w.vehicles), "eval_views": len(w.eval_poses),
        "route_m": round(float(w.step_m * (n - 1)), 2), "pose_noise": str(p.pose_noise),
        "drift": drift_figures(w.poses, w.written) if p.pose_noise != Drift.NONE else None,
        "seconds": round(seconds, 2),
        "frames_per_s": round(n / seconds, 3), "workers": workers, "contact_sheet": str(sheet),
    }
    # the camera's photometric calibration, as a driver reports exposure and a calibration gives the vignette
    write_photometric(out, {f"{k:04d}": ev - w.light.reference_ev for k, ev in enumerate(evs)},
                      w.renderer.vignette(p.height, p.width))
    # which map and level the sequence was recorded on: reconstruct builds the store from it and refuses another
    (out / "map.json").write_text(json.dumps({"map": map_path.name, "level": w.plan.level, "profile": w.plan.profile,
                                              "sha256": hashlib.sha256(map_path.read_bytes()).hexdigest()}, indent=1))
    DatasetWriter(out, w.written[0]).scene_json(_scene_json(w, p, seed, map_path, evs, shares))
    # the summary is written without timings so that a dataset is the same byte for byte for the same seed
    stored = {k: v for k, v in summary.items() if k not in ("seconds", "frames_per_s", "workers")}
    stored["contact_sheet"] = sheet.name
    (out / "summary.json").write_text(json.dumps(stored, indent=1, sort_keys=True))
    (out / WRITING).unlink()
    return summary

"""Offline batch reconstruction: every frame of a dataset fused into the tile store (``tiles/fuser.py`` fuses one
frame; the service's worker uses the same), with the vehicle-mask and residue figures scored against GT where the
dataset has it."""

from __future__ import annotations

import dataclasses
import json
import time
import warnings
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import psutil
import shapely
from tqdm import tqdm

from parkingtwin.binning import bin_factor, bin_mask
from parkingtwin.datasets import IcparkDataset, dataset_map, known_photometry, open_dataset
from parkingtwin.errors import InputError
from parkingtwin.eval.metrics import mask_scores
from parkingtwin.eval.residue import texel_residue, vehicle_footprints
from parkingtwin.frame_source import FrameSource
from parkingtwin.fusion import CHANNELS
from parkingtwin.memory import peak_rss_mb
from parkingtwin.occupancy import OccupancyTracker
from parkingtwin.params import Params, to_dict
from parkingtwin.registration import RegistrationOutcome

from .cache import TileCache
from .committer import Committer
from .fuser import FrameFuser, FrameKnown
from .prior_gain import measure_prior_gain, write_prior_gain
from .shown_exposure import shown_ev, write_shown_exposure
from .store import TileStore

__all__ = ["FRAME_NS", "MaskStats", "check_dataset_store", "reconstruct", "residues"]

FRAME_NS = 33_333_333  # a dataset without time stamps is taken as 30 frames/s
_AHEAD = 4  # frames decoded ahead of fusion by the decoding thread


@dataclass
class MaskStats:
    tp: int = 0
    fp: int = 0
    fn: int = 0

    def add(self, mask: np.ndarray, gt: np.ndarray, b: int = 1) -> None:
        """Count a frame's mask (h, w) bool, binned b x b, against its GT (H, W) bool at full size: each block's
        value is its pixels' (exactly :func:`parkingtwin.binning.unbin_mask`, without making the full mask)."""
        h, w = mask.shape
        inner = gt[:h * b, :w * b]
        hits = inner.reshape(h, b, w, b).sum((1, 3), dtype=np.int64) if b > 1 else inner.astype(np.int64)
        total = int(np.count_nonzero(gt))
        self.tp += int(hits[mask].sum())
        self.fp += int(np.count_nonzero(mask)) * b * b - int(hits[mask].sum())
        self.fn += total - int(hits[mask].sum())

    def scores(self) -> dict[str, float]:
        return mask_scores(self.tp, self.fp, self.fn)


_PLACES = ("", "_spaces", "_lanes")  # where cars stood (their footprints), the map's parking spaces, the rest


def _tile_places(store: TileStore, key: tuple, feet: shapely.Geometry | None, spaces: shapely.Geometry
                 ) -> list[np.ndarray | None]:
    """(n n,) bool per place of ``_PLACES``: the tile's floor texels whose centre lies in it (None: no footprints)."""
    n, texel, S = store.floor_n, store.geometry.floor_texel_m, store.grid.size_m
    centres = (np.arange(n) + 0.5) * texel
    X, Y = np.meshgrid(key[0] * S + centres, key[1] * S + centres)  # flat index v * n + u, as in SampleIndex
    X, Y = X.reshape(-1), Y.reshape(-1)
    in_space = shapely.contains_xy(spaces, X, Y)
    return [shapely.contains_xy(feet, X, Y) if feet is not None else None, in_space, ~in_space]


def _texel_residues(store: TileStore, tally: "_Tally", feet: shapely.Geometry | None) -> dict:
    """Per tier and place, the share of the observed floor texels that took most of their weight from vehicle pixels
    (:func:`parkingtwin.eval.residue.texel_residue`), None where none was observed. Places (``_PLACES``): inside the
    footprints of the cars that stood (``vehicle_residue``, the paper's), inside the map's parking spaces
    (``..._spaces``) and outside them, on the lanes (``..._lanes``). The fallback tier's texels (``..._fallback``)
    count where they show it (their observed tier empty). ``tally.vehicle_floor`` and ``vehicle_floor_fallback``: tile
    -> [(flat floor texels, weights from vehicle pixels), ...]."""
    spaces = shapely.union_all([shapely.Polygon(sp["polygon"]) for sp in store.spaces()])
    n = store.floor_n
    counts = np.zeros((2, len(_PLACES), 2), np.int64)  # tier, place, (residue, seen)
    for key in sorted(tally.tiles):
        acc = store.load_state(key).floor
        w1 = acc[0].numpy()  # channel ``w``
        w2 = np.where(w1 > 0, 0.0, acc[CHANNELS.index("w2")].numpy())
        places = _tile_places(store, key, feet, spaces)
        for t, (w, got) in enumerate(((w1, tally.vehicle_floor.get(key, [])),
                                      (w2, tally.vehicle_floor_fallback.get(key, [])))):
            from_vehicles = (np.bincount(np.concatenate([f for f, _ in got]), np.concatenate([v for _, v in got]),
                                         minlength=n * n) if got else np.zeros(n * n))
            for p, inside in enumerate(places):
                if inside is not None:
                    counts[t, p] += texel_residue(w, from_vehicles, inside)
    return {f"vehicle_residue{place}{tier}": round(int(r) / int(seen), 5) if seen and (p or feet is not None) else None
            for t, tier in enumerate(("", "_fallback")) for p, place in enumerate(_PLACES)
            for r, seen in [counts[t, p]]}


def residues(store: TileStore, tally: "_Tally", scene: Path | None) -> dict:
    """The vehicle residue on the floor of a run by tier and place (:func:`_texel_residues`), from the sequence's
    ``gt/scene.json`` (every figure None without one)."""
    if scene is None or not scene.exists():
        return {f"vehicle_residue{place}{tier}": None for tier in ("", "_fallback") for place in _PLACES}
    return _texel_residues(store, tally, vehicle_footprints(json.loads(scene.read_text())))


def _decoded(ds: FrameSource, gt_dir: Path, frames: range, b: int = 1):
    """(index, Frame, GT mask or None, decode seconds) of every frame (binned b x b), decoded by a thread ``_AHEAD``
    frames ahead of the caller (image decoding and the photometric correction release the GIL)."""

    def load(i: int):
        t = time.perf_counter()
        fr = ds.frame(i, bin=b)
        gt_path = gt_dir / f"{ds.names[i]}.png"
        gt = cv2.imread(str(gt_path), cv2.IMREAD_UNCHANGED) > 0 if gt_path.exists() else None  # scoring only
        return i, fr, gt, time.perf_counter() - t

    with ThreadPoolExecutor(1, thread_name_prefix="decode") as pool:
        pending: deque = deque()
        it = iter(frames)
        for i in it:
            pending.append(pool.submit(load, i))
            if len(pending) >= _AHEAD:
                break
        while pending:
            done = pending.popleft()
            nxt = next(it, None)
            if nxt is not None:
                pending.append(pool.submit(load, nxt))
            yield done.result()


def check_dataset_store(dataset: str | Path, ds: IcparkDataset, store: TileStore) -> None:
    """Refuse to fuse a sequence into a store of another map or level: by the dataset's map record (sha256, level;
    :func:`parkingtwin.datasets.dataset_map`) where it has one, and always by where its cameras are."""
    record, built = dataset_map(dataset), store.attrs.get("map", {})
    hint = f"build a store from the dataset's map: parkingtwin reconstruct {dataset} --store NEW.zarr"
    if record and record.get("sha256") and built.get("sha256") and record["sha256"] != built["sha256"]:
        raise InputError(store.path, f"was built from another map ({built.get('source')}, sha256 "
                         f"{built['sha256'][:12]}) than the dataset's {record['map']} ({record['sha256'][:12]})", hint)
    if record and record.get("level") is not None and str(record["level"]) != str(built.get("level")):
        raise InputError(store.path, f"holds level {built.get('level')} of the map; the dataset was recorded on level "
                         f"{record['level']}", hint)
    g = store.grid
    xyz = np.array([ds.pose(i)[:3, 3] for i in range(len(ds))]).reshape(-1, 3)
    free = _over_free_floor(store, xyz[:, :2])
    frame_hint = ("give the recording's odom frame in the map with --world-from-odom, or the first frame's pose with "
                  "--first-pose" if not isinstance(ds, IcparkDataset) else hint)
    if len(xyz) and free.mean() < 0.5:  # a robot drives the aisles: its cameras are over free floor
        raise InputError(dataset, f"only {int(free.sum())} of its {len(xyz)} cameras (the first at "
                         f"{np.round(xyz[0, :2], 1).tolist()} m) are over this store's free floor "
                         f"({g.ni * g.size_m:.0f} x {g.nj * g.size_m:.0f} m)", frame_hint)
    if len(xyz) and not -1.0 <= xyz[0, 2] <= 10.0:  # the floor is z = 0: a camera 50 m up is in another frame
        raise InputError(dataset, f"its first camera is at z = {xyz[0, 2]:.2f} m, not just above the floor (z = 0)",
                         frame_hint)


def _over_free_floor(store: TileStore, xy: np.ndarray, slack_m: float = 0.25) -> np.ndarray:
    """(N,) bool: which points ``xy`` (N, 2) world metres are over the floor's free space (the map's signed
    distance above ``-slack_m``: a camera beside a column or a wall stays in), by the store's TSDF raster."""
    g, voxel = store.grid, store.geometry.voxel_m
    tiles = np.floor(xy / g.size_m).astype(np.int64)
    out = np.zeros(len(xy), bool)
    known = set(store.tiles)
    for i, j in {tuple(t) for t in tiles.tolist()} & known:
        sel = np.flatnonzero((tiles[:, 0] == i) & (tiles[:, 1] == j))
        sdf = store.tsdf((i, j))
        rc = np.clip(((xy[sel] - np.array([i, j]) * g.size_m) / voxel).astype(np.int64), 0, len(sdf) - 1)
        out[sel] = sdf[rc[:, 1], rc[:, 0]] > -slack_m
    return out


@dataclass
class _Tally:
    """What a run adds up frame by frame (seconds, pixels, weights, GT mask scores, peak RSS by quarter)."""

    n: int
    fuse_s: float = 0.0
    decode_s: float = 0.0
    wait_s: float = 0.0
    occ_s: float = 0.0
    register_s: float = 0.0
    calibrate_s: float = 0.0
    pixels: int = 0
    weight: float = 0.0
    vehicle_weight: float = 0.0

    def __post_init__(self) -> None:
        self.stats = MaskStats()
        self.vehicle_floor: dict = {}
        self.vehicle_floor_fallback: dict = {}  # the fallback tier's
        self.skipped: list[str] = []
        self.tiles: set = set()  # the tiles fused into
        self.exposure: dict[str, dict] = {}  # frame name -> the self-calibration's estimate (selfcal.FrameExposure)
        self.registration: dict[str, dict] = {}  # frame name -> its registration's figures and the position fused at
        self.quarters = [0.0] * 4
        self.less_states = [0.0] * 4  # the peak RSS less the tile states held at the time (cached, being written)

    def add(self, k: int, name: str, out: dict, gt: np.ndarray | None, b: int, states_bytes: int) -> None:
        self.pixels += out["pixels"]
        self.weight += out["weight"]
        self.register_s += out["seconds"]["register"]
        self.calibrate_s += out["seconds"]["calibrate"]
        self.tiles.update(out["fused"])
        if out["exposure"] is not None:
            self.exposure[name] = out["exposure"]
        if out["registration"] is not None:
            self.registration[name] = {**out["registration"], "xyz": np.round(out["T_wc"][:3, 3], 4).tolist()}
        if out["weight"] <= 0:  # no usable pixel (no depth, a camera looking past the floor): skipped, counted
            self.skipped.append(name)
        if gt is not None:
            self.stats.add(out["mask"], gt, out["bin"] * b)
            self.vehicle_weight += out["vehicle_weight"]
            for mine, theirs in ((self.vehicle_floor, out["vehicle_floor"]),
                                 (self.vehicle_floor_fallback, out["vehicle_floor_fallback"])):
                for key, got in theirs.items():  # summed per texel at the end
                    mine.setdefault(key, []).append(got)
        q, rss = min(3, 4 * k // max(self.n, 1)), psutil.Process().memory_info().rss / 2**20
        self.quarters[q] = max(self.quarters[q], rss)
        self.less_states[q] = max(self.less_states[q], rss - states_bytes / 2**20)

    def check_skipped(self, dataset: str | Path) -> None:
        """Every frame skipped is an error; some skipped, a warning naming the first."""
        n, skipped = self.n, self.skipped
        if skipped and len(skipped) == n:
            raise InputError(dataset, f"none of its {n} frames has a usable pixel (valid depth on the map's surfaces)",
                             "check the depth images and depth scale, the intrinsics and the poses against the map")
        if skipped:
            warnings.warn(f"{dataset}: {len(skipped)} of {n} frames gave no usable pixel and were skipped "
                          f"({', '.join(skipped[:5])}{', ...' if len(skipped) > 5 else ''})", stacklevel=3)

    def figures(self) -> dict:
        n, m, has_gt = self.n, self.stats.scores(), self.stats.tp + self.stats.fn
        return {
            "frames_skipped": len(self.skipped),
            "mask_iou": round(m["iou"], 4) if has_gt else None,
            "mask_precision": round(m["precision"], 4),
            "mask_recall": round(m["recall"], 4),
            # the share of the fused colour weight that came from vehicle pixels (by the GT masks)
            "vehicle_weight_share": round(self.vehicle_weight / max(self.weight, 1e-12), 5) if has_gt else None,
            "fuse_fps": round(n / max(self.fuse_s, 1e-9), 2),
            "decode_ms": round(1000 * self.decode_s / max(n, 1), 2),
            # time the fusion waited for the decoding thread (decoding runs beside fusion)
            "decode_wait_ms": round(1000 * self.wait_s / max(n, 1), 2),
            "occupancy_ms": round(1000 * self.occ_s / max(n, 1), 2),
            # of the fusion's time a frame: the registration's and the exposure estimate's (0 where off)
            "register_ms": round(1000 * self.register_s / max(n, 1), 2),
            "calibrate_ms": round(1000 * self.calibrate_s / max(n, 1), 2),
            "pixels_per_frame": int(self.pixels / max(n, 1)),
            # the kernel's high-water mark; the quarters are sampled after each frame
            "peak_rss_mb": round(peak_rss_mb(), 1),
            "peak_rss_mb_by_quarter": [round(q, 1) for q in self.quarters],
            # the same less the tile states held (the cache, bounded by cache_mb and filling as the route reaches new
            # tiles, and the evicted states the committer is writing, at most 4)
            "peak_rss_mb_less_tile_states_by_quarter": [round(q, 1) for q in self.less_states],
            "exposure": self.exposure_figures(),
            "registration": self.registration_figures(),
        }

    def registration_figures(self) -> dict | None:
        """The registration's summary (None: off): frames by outcome, the corrections' size (median and largest step
        from the odometry's guess, metres and degrees), the directions constrained (median), the fit's iterations
        and casts of the model (mean) and per frame its figures and the position it was fused at (``frames``:
        name -> figures); the directions, iterations and casts over the frames registered (``every_frames``)."""
        if not self.registration:
            return None
        got = list(self.registration.values())
        fitted = [g for g in got if g["outcome"] != RegistrationOutcome.BETWEEN]
        registered = [g["constrained"] for g in fitted] or [0]
        step = np.array([g["step_m"] for g in got])
        outcomes = [g["outcome"] for g in got]
        return {**{o: outcomes.count(o) for o in sorted(set(outcomes))},
                "step_m_median": round(float(np.median(step)), 4), "step_m_max": round(float(step.max()), 4),
                "step_deg_max": round(max(g["step_deg"] for g in got), 4),
                "constrained_median": float(np.median(registered)),
                "iterations_mean": round(float(np.mean([g["iterations"] for g in fitted] or [0])), 2),
                "casts_mean": round(float(np.mean([g["casts"] for g in fitted] or [0])), 2),
                "frames": self.registration}

    def exposure_figures(self) -> dict | None:
        """The self-calibration's summary (None: every frame came with its exposure): frames by source, the range
        of the estimates, the vignetting at the end and each frame's exposure (``ev``: name -> stops)."""
        if not self.exposure:
            return None
        got = list(self.exposure.values())
        ev = [e["ev"] for e in got]
        return {"frames": len(got), **{s: sum(e["source"] == s for e in got) for s in ("estimated", "held")},
                "ev_min": min(ev), "ev_max": max(ev), "vignette_corner": got[-1]["vignette_corner"],
                "spread_ev_median": round(float(np.median([e["spread_ev"] for e in got])), 4),
                "ev": {name: e["ev"] for name, e in self.exposure.items()}}


@dataclass(frozen=True)
class FuseRun:
    """How an offline run fuses (the colours baked are ``params.fusion.colour_mode``): ``blind`` (no vehicle mask:
    the ablation), the tile cache's ``cache_mb``, torch's ``device``, ``progress`` bars, ``robot`` (the frames'
    identity in the store's logs; None: the sequence's id), ``frames`` (None: all), ``bag`` (a
    :class:`parkingtwin.bags.BagOptions` for a ROS recording; None: the defaults)."""

    blind: bool = False
    cache_mb: float = 512
    device: str = "cpu"
    progress: bool = False
    robot: str | None = None
    frames: range | None = None
    bag: object = None


def _fuse_all(ds: FrameSource, dataset: str | Path, store: TileStore, run: FuseRun, params: Params,
              occupancy: OccupancyTracker) -> _Tally:
    """Every frame of ``run.frames`` decoded (beside fusion), masked, fused as ``run.robot`` and seen by occupancy;
    the tallies of the run."""
    robot, frames, progress = run.robot, run.frames, run.progress
    tally = _Tally(len(frames))
    gt_dir = Path(dataset) / "gt" / "mask"
    # evicted tiles are written beside fusion, not in its way; a store that stays unwritable 10 s ends the run
    committer = Committer(store, max_pending=4, give_up_s=10.0)
    with TileCache(store, run.cache_mb, run.device, committer=committer) as cache:
        known, vignette_known = known_photometry(ds)
        exposure = dataclasses.replace(params.exposure, vignette=params.exposure.vignette and not vignette_known)
        fuser = FrameFuser(store, cache, params.dynamic, params.weights, blind=run.blind, fusion=params.fusion,
                           exposure=exposure, registration=params.registration)
        bar = tqdm(total=len(frames), desc="fuse", unit="frame", disable=not progress)
        t_wait = time.perf_counter()
        # frames are binned to the fusion's width by the reader, before its photometric correction (a quarter of the
        # work at 1280 x 720)
        b = bin_factor(ds.K.width, params.fusion.max_width_px)
        if exposure.estimate and exposure.vignette and len(known) < len(ds):
            _prime(fuser, robot, ds, frames, b, exposure.prime_frames)
        for k, (i, fr, gt, dec) in enumerate(_decoded(ds, gt_dir, frames, b)):
            tally.wait_s += time.perf_counter() - t_wait
            tally.decode_s += dec
            t = time.perf_counter()
            given = FrameKnown(0.0 if ds.names[i] in known else None,
                               gt_mask=bin_mask(gt, b) if gt is not None and b > 1 else gt)
            out = fuser.fuse(robot, i, fr.rgb, fr.depth, fr.K or ds.K, fr.T_wc, given)
            tally.fuse_s += time.perf_counter() - t
            t = time.perf_counter()
            occupancy.observe(out["K"], out["T_wc"], out["depth"], out["model_depth"], out["mask"], i * FRAME_NS,
                              f"{robot}#{i}")
            tally.occ_s += time.perf_counter() - t
            tally.add(k, ds.names[i], out, gt, b, cache.nbytes + committer.nbytes)
            bar.update()
            if progress:
                bar.set_postfix(fps=f"{(k + 1) / max(tally.fuse_s, 1e-9):.1f}", tiles=out["tiles"], refresh=False)
            t_wait = time.perf_counter()
        bar.close()
    committer.close()
    return tally


def _prime(fuser: FrameFuser, robot: str, ds: FrameSource, frames: range, b: int, n: int) -> None:
    """The vignetting estimated from the first ``n`` frames before any is fused (:meth:`FrameFuser.prime`)."""
    for i in frames[:n]:
        fr = ds.frame(i, bin=b)
        fuser.prime(robot, fr.rgb, fr.depth, fr.K or ds.K, fr.T_wc)


def reconstruct(dataset: str | Path, store: TileStore, params: Params = Params(), run: FuseRun = FuseRun()) -> dict:
    """Fuse the frames of an ICPARK-layout dataset or a ROS recording into ``store`` as ``run`` says; returns figures
    (mask IoU when GT exists), the peak RSS in each quarter of the run and the store's bytes on disk."""
    mode, blind, bag = params.fusion.colour_mode, run.blind, run.bag
    ds = open_dataset(dataset, camera_height_m=params.dataset.camera_height_m, level=params.dataset.level_camera,
                      photometric=params.dataset.photometric, bag=bag)
    check_dataset_store(dataset, ds, store)
    robot = run.robot or ds.sequence_id  # the frames' identity in the store's logs
    t0 = time.perf_counter()
    frames = run.frames or range(len(ds))
    occupancy = OccupancyTracker(store.spaces(), params.occupancy, history=True)
    occupancy.load(*store.read_occupancy())
    tally = _fuse_all(ds, dataset, store, dataclasses.replace(run, robot=robot, frames=frames), params, occupancy)
    tally.check_skipped(dataset)
    if tally.exposure:  # a twin at the self-calibration's reference: its priors follow its seen colours, and it is
        write_prior_gain(store, measure_prior_gain(store, tally.tiles, mode))  # shown at its frames' median exposure
        write_shown_exposure(store, (e["ev"] for e in tally.exposure.values()))
    store.write_occupancy(occupancy.snapshot(), occupancy.changes, occupancy.history)
    scene = Path(dataset) / "gt" / "scene.json"
    residue = residues(store, tally, scene)
    result = {"frames": len(frames), "robot": robot, "config": mode.value, "blind": blind, **residue,
              "occupancy": occupancy.counts_by_state(), **tally.figures(), "shown_ev": shown_ev(store),
              "seconds": round(time.perf_counter() - t0, 2), "store_bytes": store.bytes_on_disk(),
              "params": {k: to_dict(params)[k] for k in ("dataset", "dynamic", "weights", "fusion", "occupancy")}}
    if hasattr(ds, "report"):  # a recording: its topics and the frames it left out, counted by reason
        result["recording"] = ds.report()
    store.root.attrs["reconstruct"] = result
    store.attrs["reconstruct"] = result  # the open store's view of its attributes, for an evaluation that follows
    return result

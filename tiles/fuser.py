"""One RGB-D frame into the tile store (M_dyn + M_tex): texel addressing and the per-frame fusion chain.

Fusion is pixel-driven: each pixel's ray meets the static model (D_M) at one surface sample, so a frame's cost is
bounded by its pixels, not by the lot. Pixels on vehicles (the mask and a guard band round it), off the model, or whose
depth disagrees with the model (something the mask missed; for a depth hole, its neighbours' mean depth) give no colour.

The chain is whole-array work on the frame's pixels: the pixels that give colour are ordered once, every tile's floor
observations, then every tile's wall and every tile's ceiling observations, so each is one contiguous run of the same
arrays; points, weights, colours and texel indices are computed on those arrays with per-face lookup tables (no loop
over pixels; one over the few tiles a frame sees, for their accumulators). Frames wider than ``[fusion] max_width_px``
are binned first (:mod:`parkingtwin.binning`).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections import OrderedDict
from collections.abc import Callable, Container
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from parkingtwin.binning import bin_factor, bin_frame, bin_mask
from parkingtwin.camera import Intrinsics, camera_rays
from parkingtwin.color import srgb_to_lab_opencv
from parkingtwin.dynamic import DynamicParams, frame_mask
from parkingtwin.fusion import (
    FusionParams,
    WeightParams,
    channel_sums,
    colour_pixels,
    depth_gradient,
    first_tier_means,
    fusion_weights,
    image_quality,
    vehicle_guard,
)
from parkingtwin.geometry import SampleKind, Surface
from parkingtwin.geometry.raycast import StaticRaycaster
from parkingtwin.params import ExposureParams, RegistrationParams
from parkingtwin.registration import (
    MarkingLines,
    PoseTrack,
    Registration,
    register_frame,
)
from parkingtwin.selfcal import CLIPPED_U8, LUMA, CameraCalibration, FrameExposure, at_exposure, decode_u8

from .cache import TileCache
from .grid import TileId
from .store import TileStore

__all__ = ["ColourHits", "FrameFuser", "FrameKnown", "SampleIndex"]

_MAX_CAMERAS = 256  # robots whose photometric calibration a fuser keeps (its keyframe: 230 kB at 640 x 360)


class SampleIndex:
    """Which surface sample a point on the static model is: the texel addressing shared by fusion and rendering.

    Every face carries what its texel index needs (its tile's origin for floor and ceiling faces; its wall segment's
    start, direction, length and first column for wall faces), so a whole frame is addressed in one pass.
    """

    KINDS = tuple(SampleKind)  # the accumulators: floor, wall, ceiling

    def __init__(self, store: TileStore, rc: StaticRaycaster | None = None) -> None:
        self.store = store
        self.rc = rc or StaticRaycaster({t: store.mesh(t) for t in store.tiles})
        S = store.grid.size_m
        g = store.geometry
        self.n, self.texel, self.H = store.floor_n, g.floor_texel_m, g.storey_height_m
        self.nc, self.ceiling_texel = store.ceiling_n, g.ceiling_texel_m
        rc, F = self.rc, len(self.rc.face_tile)
        origin = np.array([[k[0] * S, k[1] * S] for k in rc.keys], np.float64).reshape(-1, 2)
        self.is_floor = rc.face_surface == Surface.FLOOR
        self.is_wall = (rc.face_surface == Surface.WALL) & (rc.face_segment >= 0)
        self.is_ceiling = (rc.face_surface == Surface.CEILING) & (self.nc > 0)
        # (F,) which accumulator a face's samples are in: FLOOR, WALL, CEILING (the kinds' order), -1 none
        self.kind = np.select([self.is_floor, self.is_wall, self.is_ceiling], list(self.KINDS), -1).astype(np.int8)
        self.face_origin = origin[rc.face_tile].astype(np.float32)  # (F, 2); float32 as the points are
        # wall faces: segment start a (F, 2), unit direction e (F, 2), columns per metre, columns, first flat column
        self.wall_a, self.wall_e = np.zeros((F, 2)), np.zeros((F, 2))
        self.wall_cpm, self.wall_cols, self.wall_start = np.zeros(F), np.ones(F, np.int64), np.zeros(F, np.int64)
        self.rows = 1
        bounds = np.searchsorted(rc.face_tile, np.arange(len(rc.keys) + 1))  # faces are in tile order
        for k, key in enumerate(rc.keys):
            walls, columns, self.rows = store.wall_layout(key)
            sel = bounds[k] + np.flatnonzero(self.is_wall[bounds[k]:bounds[k + 1]])
            if not len(sel):
                continue
            seg = rc.face_segment[sel]
            a, b = walls[seg, 0], walls[seg, 1]
            L = np.maximum(np.linalg.norm(b - a, axis=1), 1e-9)
            cols = columns[seg]
            self.wall_a[sel], self.wall_e[sel] = a, (b - a) / L[:, None]
            self.wall_cpm[sel], self.wall_cols[sel] = cols / L, cols
            self.wall_start[sel] = (np.cumsum(columns) - columns)[seg]

    def __call__(self, P: np.ndarray, face: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points (M, 3) on faces (M,) -> tile index into ``rc.keys`` (M,), flat sample index (M,), kind (M,) int8
        (0 floor, 1 wall, 2 ceiling, -1 a face with no samples: tops, outer faces, with index 0)."""
        face = np.asarray(face, np.intp)
        kind = self.kind[face]
        flat = np.zeros(len(face), np.int64)
        fl, wl, cl = (np.flatnonzero(kind == k) for k in self.KINDS)
        flat[fl] = self.floor_flat(P[fl, 0], P[fl, 1], face[fl])
        flat[wl] = self.wall_flat(P[wl, 0], P[wl, 1], P[wl, 2], face[wl])
        flat[cl] = self.ceiling_flat(P[cl, 0], P[cl, 1], face[cl])
        return self.rc.face_tile[face], flat, kind

    def _grid_flat(self, x: np.ndarray, y: np.ndarray, face: np.ndarray, n: int, texel: float) -> np.ndarray:
        # take is 4x faster than fancy indexing here; clipped as floats, the casts need no clip of their own
        top = np.float32(n - 0.5)
        u = np.clip((x - np.take(self.face_origin[:, 0], face)) * np.float32(1 / texel), 0, top).astype(np.int64)
        v = np.clip((y - np.take(self.face_origin[:, 1], face)) * np.float32(1 / texel), 0, top).astype(np.int64)
        return v * n + u

    def floor_flat(self, x: np.ndarray, y: np.ndarray, face: np.ndarray) -> np.ndarray:
        """(M,) flat floor texel ``v * N + u`` of the points (x, y) (M,) each, metres, on floor faces (M,) intp."""
        return self._grid_flat(x, y, face, self.n, self.texel)

    def ceiling_flat(self, x: np.ndarray, y: np.ndarray, face: np.ndarray) -> np.ndarray:
        """(M,) flat ceiling texel ``v * Nc + u`` of the points (x, y) (M,) each, metres, on ceiling faces (M,)."""
        return self._grid_flat(x, y, face, self.nc, self.ceiling_texel)

    def wall_flat(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, face: np.ndarray) -> np.ndarray:
        """(M,) flat wall texel ``column * rows + row`` of the points (x, y, z) (M,) each, metres, on wall faces."""
        tk = lambda a: np.take(a, face)  # noqa: E731
        s = (x - tk(self.wall_a[:, 0])) * tk(self.wall_e[:, 0]) + (y - tk(self.wall_a[:, 1])) * tk(self.wall_e[:, 1])
        col = np.minimum(np.maximum((s * tk(self.wall_cpm)).astype(np.int64), 0), tk(self.wall_cols) - 1)
        row = np.clip((z / self.H * self.rows).astype(np.int64), 0, self.rows - 1)
        return (tk(self.wall_start) + col) * self.rows + row


def _recent(cameras: OrderedDict, robot: str, new: Callable[[], object]) -> object:
    """``robot``'s entry of ``cameras`` (``new()`` for a robot not seen lately), made the most recent; the oldest
    beyond _MAX_CAMERAS dropped (a fleet's memory stays bounded)."""
    entry = cameras.pop(robot, None) or new()
    cameras[robot] = entry
    while len(cameras) > _MAX_CAMERAS:
        cameras.popitem(last=False)
    return entry


@functools.lru_cache(maxsize=4)
def _off_grid(h: int, w: int, s: int, offset: int) -> np.ndarray:
    """(h * w,) int32: ``offset`` at the pixels off the grid of every ``s``-th row and column, 0 on it."""
    off = np.full((h, w), offset, np.int32)
    off[::s, ::s] = 0
    off.flags.writeable = False
    return off.reshape(-1)


def _vehicle_floor(runs: dict, flat: torch.Tensor, wn: np.ndarray, pick: np.ndarray, keys: list) -> dict:
    """(scoring only) tile -> (flat floor texels, weights) of the observations ``pick`` (M,) bool, floor runs (the
    first ``len(keys)`` runs: run k is tile ``keys[k]``'s floor)."""
    out = {}
    for k, (a, b) in runs.items():
        if k < len(keys) and pick[a:b].any():
            v = a + np.flatnonzero(pick[a:b])
            out[keys[k]] = (flat[v].numpy(), wn[v])
    return out


@functools.lru_cache(maxsize=4)
def _ray_norm(K: Intrinsics) -> np.ndarray:
    """(H * W,) float32: distance per metre of z-depth along each pixel's ray."""
    norm = np.linalg.norm(camera_rays(K), axis=1).astype(np.float32)
    norm.flags.writeable = False
    return norm


@dataclass(frozen=True)
class FrameKnown:
    """What is known of a frame beside its pixels and pose: ``exposure_ev``, its exposure in stops relative to the
    reference where the recording gives it (0: the colours are at the reference already; None: estimated);
    ``tiles``: the tiles to fuse into (a worker's share of the floor; None: every tile); ``gt_mask`` (H, W) bool:
    the sim's vehicle mask, for scoring only."""

    exposure_ev: float | None = None
    tiles: Container[TileId] | None = None
    gt_mask: np.ndarray | None = None


@dataclass(frozen=True)
class ColourHits:
    """The pixels of a frame that give colour: ``px`` (M,) flat pixel indices, floor pixels ``[0, nf)``, wall pixels
    ``[nf, nw)``, then ceiling pixels, on model faces ``face`` (M,) at ``dist`` (M,) metres with the cosine of their
    incidence ``cos_inc`` (M,); ``second`` (M,) bool: those of the fallback tier (weighted by its window)."""

    px: np.ndarray
    nf: int
    nw: int
    face: np.ndarray
    dist: np.ndarray
    cos_inc: np.ndarray
    second: np.ndarray


@dataclass
class FrameFuser:
    """Turns one RGB-D frame into per-tile observations and fuses them through a :class:`TileCache`."""

    store: TileStore
    cache: TileCache
    dynamic: DynamicParams = field(default_factory=DynamicParams)
    weights: WeightParams = field(default_factory=WeightParams)
    blind: bool = False  # no vehicle filter (the blind baseline)
    fusion: FusionParams = field(default_factory=FusionParams)
    exposure: ExposureParams = field(default_factory=ExposureParams)
    registration: RegistrationParams = field(default_factory=RegistrationParams)

    def __post_init__(self) -> None:
        # per robot (camera), the most recent _MAX_CAMERAS: its photometric self-calibration and its odometry's
        # correction to the map (registration.PoseTrack)
        self.calibrations: OrderedDict[str, CameraCalibration] = OrderedDict()
        self.tracks: OrderedDict[str, PoseTrack] = OrderedDict()
        self.lines = MarkingLines([np.asarray(s["polygon"]) for s in self.store.spaces()])  # the painted outlines
        self.index = SampleIndex(self.store)
        self.rc = self.index.rc
        # tables per face shifted by one, so that face -1 (no hit) reads entry 0. The run key: kind * tiles + tile
        # (every tile's floor, then every tile's wall, then every tile's ceiling)
        kind = self.index.kind
        self._tiles = len(self.rc.keys)
        # int16 when it fits: numpy's stable sort is a radix sort for 16-bit keys (3x faster here)
        dtype = np.int16 if 3 * self._tiles < 2**15 else np.int32
        run = self.rc.face_tile.astype(np.int64) + self._tiles * np.maximum(kind, 0).astype(np.int64)  # no overflow
        self._run = np.r_[-1, run].astype(dtype)
        self._ceiling_weights = dataclasses.replace(self.weights, angle_zero_deg=self.weights.ceiling_angle_zero_deg)
        # the fallback tier of floor and walls: their window widened (none when it is not wider)
        wide = max(self.weights.fallback_angle_zero_deg, self.weights.angle_zero_deg)
        self._fallback_weights = dataclasses.replace(self.weights, angle_zero_deg=wide)
        self.tiered = wide > self.weights.angle_zero_deg
        # (2 (F + 1),) the cosine of the incidence a pixel on the face must exceed (w_theta is 0 at or below it), for
        # pixels on the ceiling's pixel grid and then off it; 2 (above any cosine): no colour (no samples, face -1,
        # the ceiling off its grid). Finite, so that a pixel with no depth (0) compares without a NaN. ``_cos_min``:
        # of either tier; ``_cos_first``: of the first.
        self._cos_first = self._cos_table(self.weights)
        self._cos_min = self._cos_table(self._fallback_weights)

    def _cos_table(self, floor_and_walls: WeightParams) -> np.ndarray:
        """The table of incidence cosines, floor and walls by ``floor_and_walls``' window, the ceiling by its own."""
        kind = self.index.kind
        c_floor, c_ceiling = (
            np.float32(np.cos(np.radians(p.angle_zero_deg))) for p in (floor_and_walls, self._ceiling_weights)
        )
        is_ceiling = kind == SampleKind.CEILING
        on = np.r_[2.0, np.select([kind == SampleKind.FLOOR, kind == SampleKind.WALL, is_ceiling],
                                  [c_floor, c_floor, c_ceiling], 2.0)]
        off = np.where(np.r_[False, is_ceiling], 2.0, on)
        return np.r_[on, off].astype(np.float32)

    def fuse(self, robot: str, seq: int, rgb: np.ndarray, depth: np.ndarray, K: Intrinsics, T_wc: np.ndarray,
             known: FrameKnown = FrameKnown()) -> dict:
        """Fuse one frame. rgb: (H, W, 3) uint8; depth: (H, W) float32 metres (0 invalid); T_wc: (4, 4); ``known``:
        what else is known of it (its exposure, the tiles to fuse into, a GT mask). The frame's colours are brought
        to the reference exposure by ``known.exposure_ev``, else estimated against the twin
        (:mod:`parkingtwin.selfcal`, per ``robot``) unless ``exposure.estimate`` is off. ``exposure`` in the result:
        what the estimate made of it; the tiles outside ``known.tiles`` it sees are listed as ``elsewhere``.

        A frame wider than ``fusion.max_width_px`` is binned first (:mod:`parkingtwin.binning`); the images returned
        are at the binned size, with its camera ``K``, its ``depth`` and the factor ``bin``. With ``registration``
        enabled the pose is registered to the model first (:mod:`parkingtwin.registration`; the correction carries
        over to ``robot``'s next frame): ``T_wc`` in the result is the pose fused at, ``registration`` its figures.

        Returns the vehicle mask (h, w) bool, the model depth D_M (h, w) float32 metres, the pixels fused, the
        tiles the frame fused into (``fused``) or had fused already (``replayed``: a frame sent again), and the
        fusion weight given (``weight``); with a GT vehicle mask (H, W) bool, how much of it came from vehicle pixels
        (``vehicle_weight``) and where on the floor that went (``vehicle_floor``: tile -> (flat texels, weights));
        ``seconds``: the wall time the registration and the exposure's estimate took (``register``, ``calibrate``).
        """
        gt_mask, tiles = known.gt_mask, known.tiles
        b = bin_factor(depth.shape[1], self.fusion.max_width_px)
        if b > 1:
            rgb, depth, K = bin_frame(rgb, depth, K, b)
            gt_mask = bin_mask(gt_mask, b) if gt_mask is not None else None
        t0 = time.perf_counter()
        reg = self._register(robot, seq, rgb, depth, K, T_wc) if self.registration.enabled else None
        register_s, T_wc = time.perf_counter() - t0, reg.T_wc if reg is not None else T_wc
        dm, face, mask, use, wide = self._pixels(depth, K, T_wc)
        px, run, offset1, dist, second = self._colour_pixels(use, wide, face, dm, K, T_wc)
        nf, nw = (int(e) for e in np.searchsorted(run, [self._tiles, 2 * self._tiles]))
        f = np.take(face, px).astype(np.intp)
        d = np.take(dist, px)
        hits = ColourHits(px, nf, nw, f, d, np.take(offset1, f + 1) / d, second)
        flat, w = self._observe(rgb, depth, dm, K, T_wc, hits)
        srgb, exposure, calibrate_s = self._colours(robot, (rgb, use, dm, K, T_wc), (run, flat.numpy(), px), w,
                                                    second, known)
        lab, srgb = torch.from_numpy(srgb_to_lab_opencv(srgb)), torch.from_numpy(srgb)
        wn = w.numpy()
        seen = wn > 0
        weight = float(wn.sum())
        on_vehicle = np.take(gt_mask, px) & seen if gt_mask is not None else None
        vehicle_weight = float(wn[on_vehicle & ~second].sum()) if gt_mask is not None else None  # the paper's tier
        cuts = np.r_[0, np.flatnonzero(np.diff(run)) + 1, len(run)]
        # runs that give no weight touch nothing (a tile seen only at grazing angles is not fused)
        runs = {int(run[a]): (a, b) for a, b in zip(cuts[:-1], cuts[1:], strict=False) if b > a and seen[a:b].any()}
        # (C, M): once for the frame, each run a slice of it
        sums = channel_sums(lab, srgb, w, self.fusion, torch.from_numpy(second) if second.any() else None)
        fused, replayed, elsewhere = self._into_tiles(robot, seq, runs, flat, wn, sums, tiles)
        vehicle_floor, vehicle_floor_fallback = {}, {}
        if on_vehicle is not None:  # the residue figures of each tier
            vehicle_floor = _vehicle_floor(runs, flat, wn, on_vehicle & ~second, self.rc.keys)
            vehicle_floor_fallback = _vehicle_floor(runs, flat, wn, on_vehicle & second, self.rc.keys)
        return {"mask": mask, "model_depth": dm, "K": K, "depth": depth, "bin": b, "pixels": int(seen.sum()),
                "tiles": len(fused) + len(replayed), "fused": fused, "replayed": replayed, "elsewhere": elsewhere,
                "weight": weight,
                "vehicle_weight": vehicle_weight, "vehicle_floor": vehicle_floor,
                "vehicle_floor_fallback": vehicle_floor_fallback,
                "exposure": exposure.figures() if exposure is not None else None, "T_wc": T_wc,
                "registration": reg.figures() if reg is not None else None,
                "seconds": {"register": register_s, "calibrate": calibrate_s}}

    def _pixels(self, depth: np.ndarray, K: Intrinsics, T_wc: np.ndarray) -> tuple[np.ndarray, ...]:
        """The model's depth D_M (H, W) float32 and face (H, W) at the frame's pixels, the vehicle mask and the pixels
        that may give colour to the observed tier (``use``) and to the second (``wide``), (H, W) bool each."""
        r = self.rc.render(K, T_wc, self.dynamic.static_depth_stride)
        dm, face = r["depth"], r["face"]
        if self.blind:
            use = dm > 0
            return dm, face, np.zeros(depth.shape, bool), use, use
        mask = frame_mask(depth, dm, K, T_wc, self.dynamic)
        use = colour_pixels(depth, dm, mask, self.fusion, self.dynamic.dilate_px)
        if not self.tiered:
            return dm, face, mask, use, use
        # the fallback tier: only pixels with depth of their own (a dark car body is a depth hole the mask misses,
        # whose neighbours at a grazing angle are floor), farther from the vehicle mask and from anything that
        # stands in front of the model (a far car too small for the mask, whose shadow is on the floor)
        front = (depth > 0) & (depth < dm - self.fusion.agree_m)
        return dm, face, mask, use, use & (depth > 0) & ~vehicle_guard(mask | front, self.weights.fallback_guard_px)

    def prime(self, robot: str, rgb: np.ndarray, depth: np.ndarray, K: Intrinsics, T_wc: np.ndarray) -> None:
        """Pair one raw frame for ``robot``'s vignetting fit (:class:`parkingtwin.selfcal.VignetteFit`) without
        fusing it: an offline run primes the fit with its first frames, so that no frame is fused before the
        vignetting is known. Arguments as :meth:`fuse`'s."""
        b = bin_factor(depth.shape[1], self.fusion.max_width_px)
        if b > 1:
            rgb, depth, K = bin_frame(rgb, depth, K, b)
        dm, _, _, use, _ = self._pixels(depth, K, T_wc)
        self._calibration(robot).vignetting.observe(rgb, use, dm, K, T_wc)

    def _register(self, robot: str, seq: int, rgb: np.ndarray, depth: np.ndarray, K: Intrinsics,
                  T_odom: np.ndarray) -> Registration:
        """Frame ``seq``'s pose registered to the model from ``robot``'s odometry ``T_odom`` (4, 4), carried by its
        pose track (:meth:`parkingtwin.registration.PoseTrack.follow`)."""
        p = self.registration
        track = _recent(self.tracks, robot, lambda: PoseTrack(p))
        return track.follow(seq, T_odom, lambda guess: register_frame(depth, K, guess, self.rc, p, rgb, self.lines), p)

    def _calibration(self, robot: str) -> CameraCalibration:
        """``robot``'s calibration (a new one for a robot not seen lately: a fleet's memory stays bounded)."""
        return _recent(self.calibrations, robot, lambda: CameraCalibration(self.exposure))

    def _colours(self, robot: str, frame: tuple, obs: tuple, w: torch.Tensor, second: np.ndarray, known: FrameKnown
                 ) -> tuple[np.ndarray, FrameExposure | None, float]:
        """The observations' sRGB (M, 3) float32 in [0, 1]: brought to the reference by ``known.exposure_ev`` where
        the frame's exposure is known, else by the estimate (:meth:`_calibrate`, unless ``exposure.estimate`` is
        off); the estimate (None where none was made) and the seconds it took. ``frame`` and ``obs`` (runs, flat
        texels, pixels) as :meth:`_calibrate`'s."""
        raw = np.take(frame[0].reshape(-1, 3), obs[2], axis=0)
        if known.exposure_ev is None and self.exposure.estimate:
            t0 = time.perf_counter()
            srgb, exposure = self._calibrate(robot, frame, (*obs, raw), w, second, known.tiles)
            return srgb, exposure, time.perf_counter() - t0
        if known.exposure_ev:
            return at_exposure(raw, known.exposure_ev), None, 0.0
        return np.multiply(raw, np.float32(1 / 255), dtype=np.float32), None, 0.0

    def _calibrate(self, robot: str, frame: tuple, obs: tuple, w: torch.Tensor, second: np.ndarray,
                   only: Container[TileId] | None) -> tuple[np.ndarray, FrameExposure]:
        """A raw frame's observations brought to the twin's reference exposure (:mod:`parkingtwin.selfcal`).

        Args: ``frame`` (rgb (H, W, 3) uint8, the pixels that may give colour (H, W) bool, the model's depth (H, W),
        the (binned) camera, T_wc); the observations' runs, flat texels, pixels (M,) each and raw colours (M, 3)
        uint8; their weights ``w`` (M,), ``second`` (M,) bool the fallback tier's (not compared: grazing views).
        Returns their sRGB (M, 3) float32 in [0, 1] and the estimate."""
        (rgb, use, dm, K, T_wc), (run, flat, px, raw) = frame, obs
        cal = self._calibration(robot)
        if self.exposure.vignette:
            cal.vignetting.observe(rgb, use, dm, K, T_wc)
        pick = np.flatnonzero((w.numpy() > 0) & ~second)
        matte = pick[run[pick] >= self._tiles]  # walls and ceiling (runs: every tile's floor first)
        if self.exposure.matte_only and len(matte) >= 2 * self.exposure.min_shared:
            pick = matte
        pick = pick[:: max(1, len(pick) // (5 * self.exposure.max_samples // 4))]  # even, still in run order
        # the mean luminance sets a camera's reference where its first frame shares nothing with the twin
        mean_luminance = float(cv2.mean(decode_u8(rgb) @ LUMA, use.astype(np.uint8))[0]) if not cal.frames else 0.0
        clipped = raw[pick].max(1) >= CLIPPED_U8
        est = cal.estimate(cal.correct(raw[pick], px[pick], K, np.zeros(3)), clipped,
                           self._twin_means(run[pick], flat[pick], only), mean_luminance)
        return cal.correct(raw, px, K, est.ev), est

    def _twin_means(self, run: np.ndarray, flat: np.ndarray, only: Container[TileId] | None) -> np.ndarray:
        """(M, 1 or 4) float32 the twin's observed-tier means (:func:`parkingtwin.fusion.first_tier_means`) at the
        samples of runs ``run`` (M,), sorted, flat indices ``flat`` (M,); NaN where a sample holds less than
        ``exposure.min_twin_weight`` or its tile is another worker's."""
        T = self._tiles
        rgb = self.exposure.per_channel
        out = np.full((len(run), 4 if rgb else 1), np.nan, np.float32)
        cuts = np.r_[0, np.flatnonzero(np.diff(run)) + 1, len(run)]
        spans = [(int(a), int(b)) for a, b in zip(cuts[:-1], cuts[1:], strict=True) if b > a]
        keys = {int(run[a]): self.rc.keys[int(run[a]) % T] for a, _ in spans}
        with self.cache.holding(k for k in keys.values() if only is None or k in only):
            for a, b in spans:
                key = keys[int(run[a])]
                if only is not None and key not in only:
                    continue
                state = self.cache.get(key)
                with state.lock:
                    acc = (state.floor, state.wall, state.ceiling)[int(run[a]) // T]
                    out[a:b] = first_tier_means(acc, torch.from_numpy(flat[a:b]), self.exposure.min_twin_weight,
                                                rgb).numpy()
        return out

    def _colour_pixels(self, use: np.ndarray, wide: np.ndarray, face: np.ndarray, dm: np.ndarray, K: Intrinsics,
                       T_wc: np.ndarray) -> tuple[np.ndarray, ...]:
        """The pixels that give colour: usable, on a face with samples, and within its incidence window (w_theta is 0
        beyond it: cos = |c - n . eye| / distance on the face's plane n . x = c), the ceiling on its pixel grid; beyond
        the observed tier's window only where ``wide`` (H, W) bool (usable and farther from the vehicle mask).
        Returns the flat pixel indices (M,) sorted by run (each tile's floor, wall, then ceiling observations), their
        runs (M,), |c - n . eye| per face + 1 (F + 1,), the distance of every pixel (H W,) metres and (M,) bool the
        pixels of the fallback tier."""
        face1 = face.reshape(-1) + 1
        eye = T_wc[:3, 3].astype(np.float32)
        offset1 = np.r_[np.float32(0), np.abs(self.rc.face_plane[:, 3] - self.rc.face_plane[:, :3] @ eye)]
        dist = dm.reshape(-1) * _ray_norm(K)
        s = self.fusion.ceiling_stride
        grid = face1 if s <= 1 else face1 + _off_grid(K.height, K.width, s, len(self._run))
        offset = np.take(offset1, face1)
        px = np.flatnonzero(use.reshape(-1) & (offset > np.take(self._cos_min, grid) * dist))  # either tier's window
        second = np.zeros(len(px), bool)
        if self.tiered:  # of those, the pixels beyond the observed tier's window, kept where ``wide``
            g = np.take(grid, px)
            second = np.take(offset, px) <= np.take(self._cos_first, g) * np.take(dist, px)
            keep = ~second | np.take(wide.reshape(-1), px)
            px, second = px[keep], second[keep]
        run = np.take(self._run, np.take(face1, px))
        order = np.argsort(run, kind="stable")
        return px[order], run[order], offset1, dist, second[order]

    def _into_tiles(self, robot: str, seq: int, runs: dict, flat: torch.Tensor, wn: np.ndarray, sums: torch.Tensor,
                    only: Container[TileId] | None = None) -> tuple[list, list, list]:
        """Each touched tile's floor, wall and ceiling runs into the cache (of the tiles in ``only``); the tiles fused,
        those replayed and those left to other workers. flat: (M,) texels; wn: (M,) weights; sums: (C, M) their
        accumulator sums (``channel_sums``)."""
        fused, replayed, elsewhere = [], [], []

        def obs(a: int, b: int) -> tuple:  # a run's texels and sums (contiguous per run); none for an empty run
            return (flat[a:b], sums[:, a:b].T) if b > a else (None, None)

        T = self._tiles
        tiles = sorted({k % T for k in runs})
        with self.cache.holding(self.rc.keys[t] for t in tiles):
            for tile in tiles:
                (fa, fb), (wa, wb), (ca, cb) = (runs.get(k * T + tile, (0, 0)) for k in self.index.KINDS)
                key = self.rc.keys[tile]
                if only is not None and key not in only:
                    elsewhere.append(key)
                    continue
                new = self.cache.fuse(key, robot, seq, {Surface.FLOOR: obs(fa, fb), Surface.WALL: obs(wa, wb),
                                                        Surface.CEILING: obs(ca, cb)})
                (fused if new else replayed).append(key)
        return fused, replayed, elsewhere

    def _observe(self, rgb: np.ndarray, depth: np.ndarray, dm: np.ndarray, K: Intrinsics, T_wc: np.ndarray,
                 hits: ColourHits) -> tuple[torch.Tensor, ...]:
        """The observations of the pixels ``hits`` gives, in a frame of colour ``rgb`` (H, W, 3) uint8, ``depth`` and
        model depth ``dm`` (H, W) float32 metres, seen by ``K`` at ``T_wc`` (4, 4).
        Returns flat texel index (M,) int64 and weight (M,), torch on the CPU."""
        px, nf, nw, f, dist, cos_inc, second = (hits.px, hits.nf, hits.nw, hits.face, hits.dist, hits.cos_inc,
                                                hits.second)
        # the points, by columns: direction R (rx, ry, 1) from the camera's rays, times the z-depth t
        rays = camera_rays(K)
        rx, ry, t = np.take(rays[:, 0], px), np.take(rays[:, 1], px), np.take(dm, px)
        R, eye = T_wc[:3, :3].astype(np.float32), T_wc[:3, 3].astype(np.float32)
        x, y = ((R[j, 0] * rx + R[j, 1] * ry + R[j, 2]) * t + eye[j] for j in range(2))
        z = (R[2, 0] * rx[nf:nw] + R[2, 1] * ry[nf:nw] + R[2, 2]) * t[nf:nw] + eye[2]  # walls only
        grad = np.take(depth_gradient(depth, dm), px)
        q = image_quality(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), self.weights)
        w = torch.cat(
            [
                fusion_weights(torch.from_numpy(cos_inc[s]), torch.from_numpy(dist[s]), torch.from_numpy(grad[s]), q, p)
                for s, p in ((slice(0, nw), self.weights), (slice(nw, None), self._ceiling_weights))
            ]
        )
        if second.any():
            k = np.flatnonzero(second)
            w[k] = fusion_weights(torch.from_numpy(cos_inc[k]), torch.from_numpy(dist[k]), torch.from_numpy(grad[k]),
                                  q, self._fallback_weights)
        ix = self.index
        flat = np.concatenate([ix.floor_flat(x[:nf], y[:nf], f[:nf]), ix.wall_flat(x[nf:nw], y[nf:nw], z, f[nf:nw]),
                               ix.ceiling_flat(x[nw:], y[nw:], f[nw:])])
        return torch.from_numpy(flat), w

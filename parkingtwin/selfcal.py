"""Photometric self-calibration: each frame's exposure and the lens' vignetting estimated from the frames themselves.

A robot's camera runs auto-exposure and records its frames as they came off the sensor; nothing tells the fusion
how bright each frame was taken. The twin does: the surface samples a frame shares with the frames before it hold
those frames' colours, brought to one reference exposure. So, before a frame's colours are added,

- its **exposure** is the ratio of the frame's linear luminance to the twin's over the samples both hold (the
  twin keeps a mean of linear luminance for it, ``w_Y``; a ratio of sums, so that zero-mean noise and the texture
  within a sample average out), the observations the twin disagrees with (three median deviations: a car the mask
  missed, a highlight, a misregistered edge) left out. Only observed-tier observations count (the paper's incidence
  window, off the vehicle mask, depth agreeing: the pixels fusion trusts), of walls and ceiling where they share
  enough (``matte_only``: a floor's highlights move with the camera), on samples with at least ``min_twin_weight``
  of fused weight, whose raw colour is not clipped and whose luminance at the frame's coarse exposure (the median
  ratio) is in the sensor's range, L* 20 to 85 (chosen by the twin's colour, not the frame's own noisy values).
  With fewer than ``min_shared`` the last estimate is kept;
- the **vignetting** is a smooth even polynomial in the normalised image coordinates ``x = (u - cx) / (W / 2)``,
  ``y = (v - cy) / (H / 2)``: ``log2 V = c1 x^2 + c2 y^2 + c3 x^4 + c4 x^2 y^2 + c5 y^4`` (radial fall-off of any
  aspect, centred on the principal point; 1 at the centre), fitted from pairs of views of one point in two frames
  (:class:`VignetteFit`), which do not depend on the twin;
- the frame's linear colours are divided by ``2^ev V(x, y)`` (:meth:`CameraCalibration.correct`).

The chain is anchored by the twin: each frame is compared with the weighted mean of every earlier frame that saw the
same samples, not with its predecessor alone, and a route that comes back to where it was is compared with what it
saw there. What still drifts is what any frame-to-twin comparison carries (on an ICPARK region, 0.08 stops over
4,300 frames, 0.72 before the comparison moved from L* to linear luminance: ``benchmarks/RESULTS.md``, "Raw
frames"). The reference is set by a camera's
first frame that shares nothing with the twin: the exposure at which its mean linear luminance is
``reference_grey`` (a normally exposed photograph's mid-grey), so that the twin looks normally exposed wherever the
camera starts; its bakes show it at the median of its frames' exposures (``parkingtwin.tiles.shown_exposure``).
The twin's overall brightness beyond that is one gain no system knows without a calibration (the evaluation's
protocol removes it, and ``eval`` reports the twin as seen after one gain too). The camera response
is taken as sRGB's: estimating it needs exposure brackets of one scene (Debevec and Malik 1997) or many exposures
per sample, which a forward-driving robot does not give with enough spread; a response far from sRGB shows as a
residual the ratio and the vignetting fit do not absorb.

Memory is constant per camera: the last exposure, the fit's 5 x 5 sums and one keyframe at half resolution.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np

from .camera import Intrinsics, camera_rays
from .params import ExposureParams

__all__ = ["CLIPPED_U8", "LUMA", "SENSOR_Y", "CameraCalibration", "FrameExposure", "VignetteFit", "at_exposure",
           "decode_u8", "normalised_xy", "srgb_decode", "srgb_encode", "vignette_basis"]

_LOW = 0.02  # raw sRGB below this (near black) tells nothing of the gain
CLIPPED_U8 = 247  # a raw byte at or above this may be clipped: its colour tells nothing of the gain either
LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)  # (3,) linear sRGB -> luminance Y
# samples the frame should see out of this raw luminance range (L* 20 to 85; the twin's luminance at the frame's
# coarse exposure) are left out: near black, the sensor's noise is clipped at zero (a dark sample reads brighter
# than it is); near white, some of the frames the twin holds were clipped there (it is darker than the scene)
SENSOR_Y = (0.0299, 0.6601)
_Y_MIN, _Y_MAX = SENSOR_Y
_OUTLIER_EV = 0.15  # a pair of views of one point this far from the frame's median disagree for another reason
_PAIR_STRIDE = 4  # the current frame's pixels paired with the keyframe: one in 4 x 4
# once the vignetting fit holds and has had 50 frames paired, one frame in 8 is paired (a lens' vignetting is fixed)
_SETTLED_AFTER, _SETTLED_EVERY = 50, 8


def srgb_decode(s: np.ndarray) -> np.ndarray:
    """sRGB in [0, 1] -> linear in [0, 1], any shape, float32."""
    s = np.asarray(s, np.float32)
    return np.where(s <= 0.04045, s * np.float32(1 / 12.92), ((s + 0.055) * np.float32(1 / 1.055)) ** 2.4)


_X = np.arange(256) / 255.0  # the 256 codes decoded in float64, then stored as float32
_DECODE_U8 = np.where(_X <= 0.04045, _X / 12.92, ((_X + 0.055) / 1.055) ** 2.4).astype(np.float32)
# the correction's gains in steps of 1/256 stop (0.27 %: a tenth of a code value at mid-grey), 8 stops either way
_GAIN_STEPS_PER_EV, _GAIN_ZERO = 256, 8 * 256


def decode_u8(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 sRGB -> float32 linear in [0, 1] (a 256-entry table)."""
    return np.take(_DECODE_U8, rgb)


def at_exposure(rgb: np.ndarray, ev: float) -> np.ndarray:
    """(..., 3) float32 sRGB in [0, 1] of raw colours ``rgb`` (..., 3) uint8 taken at exposure ``ev`` (stops), brought
    to the reference (a look-up in the correction's table, :func:`_gain_table`)."""
    step = int(np.clip(np.rint(-ev * _GAIN_STEPS_PER_EV), -_GAIN_ZERO, _GAIN_ZERO)) + _GAIN_ZERO
    return np.take(_gain_table(), rgb.astype(np.int32) + step * 256)


def srgb_encode(lin: np.ndarray) -> np.ndarray:
    """Linear -> sRGB in [0, 1] (clipped), any shape, float32."""
    x = np.clip(np.asarray(lin, np.float32), 0.0, 1.0)
    return np.where(x <= 0.0031308, x * np.float32(12.92), np.float32(1.055) * x ** np.float32(1 / 2.4) - 0.055)


def _linear(s: float) -> float:
    return float(srgb_decode(np.float32(s)))


def vignette_basis(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(M, 5) the vignetting polynomial's terms at normalised image coordinates x, y (M,)."""
    x2, y2 = x * x, y * y
    return np.stack([x2, y2, x2 * x2, x2 * y2, y2 * y2], 1)


@dataclass
class FrameExposure:
    """What the calibration made of one frame: ``ev`` (its exposure in stops relative to the twin's reference; (3,)
    per channel, else one value repeated), ``source`` (``estimated``, ``held``: too little shared with the twin, the
    last kept; ``reference``: the first frame), ``shared`` (observations compared), ``spread`` (the residuals'
    median absolute deviation, stops: how well the frame agrees with the twin) and ``vignette`` (the corner's
    attenuation in use, V(1, 1))."""

    ev: np.ndarray
    source: str
    shared: int
    spread: float
    vignette: float

    def figures(self) -> dict:
        return {"ev": round(float(self.ev.mean()), 4), "ev_rgb": [round(float(v), 4) for v in self.ev],
                "source": self.source, "shared": self.shared, "spread_ev": round(self.spread, 4),
                "vignette_corner": round(self.vignette, 4)}


@dataclass
class CameraCalibration:
    """The running photometric calibration of one camera (one robot): its last exposure and its vignetting fit.

    Per frame: :meth:`VignetteFit.observe` (``vignetting``), :meth:`estimate` with a subsample of the frame's
    observations and the twin at them, then :meth:`correct` its colours."""

    params: ExposureParams = field(default_factory=ExposureParams)
    frames: int = 0
    ev: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self) -> None:
        self.vignetting = VignetteFit(self.params)

    def estimate(self, srgb: np.ndarray, clipped: np.ndarray, twin: np.ndarray,
                 mean_luminance: float) -> FrameExposure:
        """The exposure of a frame from its observations of samples the twin holds.

        Args:
            srgb: (S, 3) float32 the frame's colours at (a subsample of) its observations, freed of the vignetting
                but at the frame's own exposure (:meth:`correct` with ``ev`` 0). clipped: (S,) bool those whose raw
                colour was clipped. twin: (S, 1) float32 the twin's linear luminance there, or (S, 4) it and sRGB with
                ``per_channel`` (:func:`parkingtwin.fusion.first_tier_means`; NaN where it holds too little).
            mean_luminance: the frame's mean raw linear luminance (a camera's first frame that shares nothing with
                the twin sets the reference by it: the exposure at which it is ``reference_grey``).
        """
        p = self.params
        first = self.frames == 0
        self.frames += 1
        Y, y = twin[:, 0], srgb_decode(srgb) @ LUMA  # the twin's and the frame's luminance
        idx = self._comparable(y, clipped, Y, np.isfinite(twin).all(1))
        if len(idx) > p.max_samples:  # an even subsample: 8,000 observations say as much as 100,000
            idx = idx[:: len(idx) // p.max_samples + 1]
        if len(idx) < p.min_shared:
            if first:  # the twin's reference: this frame normally exposed, whatever zone the camera starts in
                self.ev = np.full(3, np.log2(max(mean_luminance, 1e-6) / p.reference_grey))
            return FrameExposure(self.ev.copy(), "reference" if first else "held", len(idx), 0.0, self.corner())
        # compared in linear luminance, the domain exposure scales, by a ratio of sums: zero-mean noise and the
        # texture within a sample average out there, where a mean of L* (concave in Y) holds them as a bias that
        # depends on the views (0.005 stops an estimate, carried along the chain: 0.087 stops over 300 frames
        # against 0.016 in Y); both sides by the exact transfer function (OpenCV's tabulated L* is up to 0.01 stops
        # off, unevenly between a raw level and the reference's)
        y_frame, y_twin = y[idx], Y[idx]
        ratio = y_frame / y_twin
        dev = ratio / np.median(ratio) - 1.0
        mad = float(np.median(np.abs(dev)))
        # what the twin disagrees with is left out, by a window even in linear light as the noise is (one even in
        # log ratios cuts more of the dark tail: 0.003 stops at 15 % noise)
        inl = np.abs(dev) < max(3.0 * 1.4826 * mad, 0.035)
        spread = float(np.log2(1.0 + mad))
        ev = np.full(3, np.log2(y_frame[inl].sum() / y_twin[inl].sum()))
        if p.per_channel:  # the balance of the channels from their linear sums, its level the luminance's
            lin_f, lin_t = srgb_decode(srgb[idx[inl]]).sum(0), srgb_decode(twin[idx[inl], 1:]).sum(0)
            balance = np.log2(np.maximum(lin_f, 1e-9) / np.maximum(lin_t, 1e-9))
            ev = ev + balance - float(LUMA @ balance)
        self.ev = ev
        return FrameExposure(ev.copy(), "estimated", len(idx), spread, self.corner())

    def _comparable(self, y: np.ndarray, clipped: np.ndarray, Y: np.ndarray, held: np.ndarray) -> np.ndarray:
        """The observations to compare (indices into the frame's raw luminance ``y`` (S,)): where the twin holds
        luminance ``Y`` (S,) (``held``), the raw colour is not ``clipped``, and the twin's luminance at the frame's
        coarse exposure (the median log ratio) lies in the sensor's range: chosen by the twin's colour, never by the
        frame's own noisy values (leaving out the frame's darkest observations made it look brighter than it was: 0.0007
        stops a frame into the chain), but for clipping and the coarse exposure. At the raw level, since the sensor's
        range is the raw frame's (at the twin's reference, a dark zone's camera, 3 stops up, shared too little); at the
        frame's own coarse level, not the last frame's (an auto-exposure jump of 1.7 stops left one frame too few to
        compare, and the last estimate it kept put 0.2 stops into every frame after it)."""
        ok = np.flatnonzero(held & ~clipped)
        y_ok = y[ok]
        own = (y_ok > _Y_MIN) & (y_ok < _Y_MAX)
        coarse = float(np.median(np.log2(y_ok[own] / Y[ok][own]))) if own.sum() >= self.params.min_shared else \
            float(self.ev.mean())
        raw = Y[ok] * np.float32(2.0 ** coarse)
        return ok[(raw > _Y_MIN) & (raw < _Y_MAX)]

    def corner(self) -> float:
        """The vignetting in use at the image's corner, V(1, 1) (1: none)."""
        coef = self.vignetting.coef if self.params.vignette else np.zeros(5)
        return float(2.0 ** (vignette_basis(np.ones(1), np.ones(1))[0] @ coef))

    def correct(self, rgb: np.ndarray, px: np.ndarray, K: Intrinsics, ev: np.ndarray) -> np.ndarray:
        """(M, 3) float32 sRGB in [0, 1] of raw colours ``rgb`` (M, 3) uint8 at pixels ``px`` (M,) of a frame of
        camera ``K`` at exposure ``ev`` (3,), freed of it and of the vignetting: one look-up per colour in a table of
        (gain step, byte) (:func:`_gain_table`). A clipped colour is corrected as it is, as a recording's own
        calibration does (left out, the lamps the frames clip were left to the inference: -1.8 dB by the protocol)."""
        steps = np.rint(-np.asarray(ev, np.float64) * _GAIN_STEPS_PER_EV).astype(np.int32)  # (3,)
        level = np.take(self._vignette_steps(K), px)[:, None] + (steps + _GAIN_ZERO)[None, :]
        np.clip(level, 0, 2 * _GAIN_ZERO, out=level)
        level *= 256
        level += rgb
        return np.take(_gain_table(), level)

    def _vignette_steps(self, K: Intrinsics) -> np.ndarray:
        """(H W,) int32 -log2 V at every pixel of camera ``K`` in gain steps (kept while the fit moves by less than
        0.1 % anywhere, and the camera stays)."""
        coef = self.vignetting.coef if self.params.vignette else np.zeros(5)
        cached = getattr(self, "_steps", None)
        if cached is None or cached[0] != K or np.abs(cached[1] - coef).sum() > 0.0015:
            steps = np.rint(-_log2_vignette(K, coef) * _GAIN_STEPS_PER_EV).astype(np.int32)
            self._steps = (K, coef.copy(), steps)
        return self._steps[2]


def _log2_vignette(K: Intrinsics, coef: np.ndarray) -> np.ndarray:
    """(H W,) float64 log2 V at every pixel of camera ``K`` (:func:`vignette_basis` times ``coef`` (5,)), by rows and
    columns: the polynomial is a sum of terms in x alone, y alone and x^2 y^2 (0.8 ms at 640 x 360 against 8 ms for
    the basis of every pixel, the same steps)."""
    x = (np.arange(K.width, dtype=np.float32) - np.float32(K.cx)) * np.float32(2 / K.width)
    y = (np.arange(K.height, dtype=np.float32) - np.float32(K.cy)) * np.float32(2 / K.height)
    x2, y2 = x * x, y * y
    c = np.asarray(coef, np.float64)
    v = (c[1] * y2 + c[4] * y2 * y2)[:, None] + (c[0] * x2 + c[2] * x2 * x2)[None, :]
    v += c[3] * (y2[:, None] * x2[None, :])
    return v.reshape(-1)


@functools.lru_cache(maxsize=1)
def _gain_table() -> np.ndarray:
    """(levels * 256,) float32: byte ``b`` of sRGB at gain step ``l`` (2^((l - _GAIN_ZERO) / _GAIN_STEPS_PER_EV)),
    at ``l * 256 + b``: decoded, scaled and encoded again."""
    gains = np.exp2((np.arange(2 * _GAIN_ZERO + 1) - _GAIN_ZERO) / _GAIN_STEPS_PER_EV).astype(np.float32)
    table = srgb_encode(_DECODE_U8[None, :] * gains[:, None]).reshape(-1)
    table.flags.writeable = False
    return table


def normalised_xy(px: np.ndarray, K: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """(M,) float32 x, y: the normalised image coordinates (module docstring) of flat pixel indices ``px`` (M,)."""
    x = ((px % K.width).astype(np.float32) - np.float32(K.cx)) * np.float32(2 / K.width)
    y = ((px // K.width).astype(np.float32) - np.float32(K.cy)) * np.float32(2 / K.height)
    return x, y


@dataclass
class _Keyframe:
    """A frame kept for pairing, at half resolution in float16 (230 kB at 640 x 360): its luminance is box-filtered
    already, and a pair's depth test allows centimetres."""

    lum: np.ndarray  # (H / 2, W / 2) float16 raw linear luminance, 3 x 3 box-filtered; NaN where unusable
    depth: np.ndarray  # (H / 2, W / 2) float16 the model's z-depth, metres
    T_cw: np.ndarray  # (4, 4) world -> camera
    K: Intrinsics
    age: int = 0


class VignetteFit:
    """The vignetting from pairs of views of one point: the point at pixel p of a frame and at pixel q of a keyframe
    a few frames before, both on the static model, neither on a vehicle, give
    ``log2 Y(p) - log2 Y_key(q) = dev + log2 V(p) - log2 V(q)``, linear in V's polynomial; ``dev`` (the two frames'
    exposures) is removed by taking each frame's pairs about their mean. Their normal equations are summed with a
    memory of ``vignette_frames`` frames (constant memory: a 5 x 5 matrix and the keyframe), robustly (pairs
    beyond ``_OUTLIER_EV`` of the frame's median are left out), and solved when the image is covered.

    Unlike residuals against the twin, the pairs do not depend on how well the twin is corrected already (the twin
    mixes views from other image positions: a fit against it converged to 0.69 at the corner where the lens gave
    0.65, and its bias put 0.4 stops of drift into the exposures over 600 frames)."""

    def __init__(self, params: ExposureParams) -> None:
        self.params = params
        self.coef = np.zeros(5)  # log2 V = vignette_basis(x, y) @ coef
        self._AtA, self._Atb, self._cover = np.zeros((5, 5)), np.zeros(5), np.zeros((3, 3))
        self._key: _Keyframe | None = None
        self._frames = self._pairings = 0

    def observe(self, rgb: np.ndarray, usable: np.ndarray, depth: np.ndarray, K: Intrinsics,
                T_wc: np.ndarray) -> None:
        """Pair one frame with the keyframe, update the fit, and make the frame the keyframe once the keyframe is
        ``vignette_pair_frames`` frames old. Once the fit holds and has had ``_SETTLED_AFTER`` frames paired, one
        frame in ``_SETTLED_EVERY`` is paired (the others only renew the keyframe when it is due).

        Args:
            rgb: (H, W, 3) uint8 the frame as recorded. usable: (H, W) bool pixels that may give colour (static,
                depth agreeing). depth: (H, W) float32 the model's z-depth (0 off the model). T_wc: (4, 4).
        """
        key = self._key
        self._frames += 1
        renew = key is None or key.K != K or key.age + 1 >= self.params.vignette_pair_frames
        if key is not None:
            key.age += 1
        settled = self._pairings >= _SETTLED_AFTER and self.coef.any()
        pair = key is not None and key.K == K and (not settled or self._frames % _SETTLED_EVERY == 0)
        if not renew and not pair:
            return
        # the luminance box-filtered at every pixel, then kept at every other (the keyframe's grid; the pairs take
        # every other of those)
        Y = cv2.blur(cv2.transform(cv2.LUT(rgb, _DECODE_U8), LUMA[None]), (3, 3))[::2, ::2]
        half = rgb[::2, ::2]
        top = np.maximum(np.maximum(half[..., 0], half[..., 1]), half[..., 2])
        depth = np.ascontiguousarray(depth[::2, ::2])
        Y = np.where(usable[::2, ::2] & (depth > 0) & (Y > _linear(_LOW)) & (top < CLIPPED_U8), Y, np.float32(np.nan))
        if pair:
            self._pairings += 1
            self._pair(Y, depth, K, T_wc, key)
        if renew:
            self._key = _Keyframe(Y.astype(np.float16), depth.astype(np.float16), np.linalg.inv(T_wc), K)

    def _pair(self, Y: np.ndarray, depth: np.ndarray, K: Intrinsics, T_wc: np.ndarray, key: _Keyframe) -> None:
        """The frame's pixels (one in ``_PAIR_STRIDE`` squared) paired with the keyframe's into the sums. ``Y`` and
        ``depth``: (H / 2, W / 2) float32 at every other pixel of camera ``K``, as the keyframe's."""
        H, W = K.height, K.width
        s = _PAIR_STRIDE // 2
        on = np.flatnonzero(np.isfinite(Y[::s, ::s]).reshape(-1))
        w_s = -(-Y.shape[1] // s)
        at = (on // w_s) * s * Y.shape[1] + (on % w_s) * s  # on the half grid
        px = (on // w_s) * _PAIR_STRIDE * W + (on % w_s) * _PAIR_STRIDE  # in the frame
        if len(px) < self.params.min_shared:
            return
        Y, z = Y.reshape(-1)[at], depth.reshape(-1)[at]
        P = (camera_rays(K)[px] * z[:, None]) @ T_wc[:3, :3].T.astype(np.float32) + T_wc[:3, 3].astype(np.float32)
        Q = P @ key.T_cw[:3, :3].T.astype(np.float32) + key.T_cw[:3, 3].astype(np.float32)
        zq = Q[:, 2]
        front = zq > 0.1
        u = np.rint(K.fx * Q[:, 0] / np.where(front, zq, 1) + K.cx)
        v = np.rint(K.fy * Q[:, 1] / np.where(front, zq, 1) + K.cy)
        inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        u, v, px, zq = u[inside].astype(np.int64), v[inside].astype(np.int64), px[inside], zq[inside]
        half = (v // 2) * key.lum.shape[1] + u // 2
        Yk = key.lum.reshape(-1)[half].astype(np.float32)
        near = np.abs(key.depth.reshape(-1)[half].astype(np.float32) - zq) < 0.05 + 0.02 * zq  # not occluded there
        seen = np.isfinite(Yk) & near
        px, q = px[seen], (v * W + u)[seen]
        if len(px) < self.params.min_shared:
            return
        d = np.log2(Y[inside][seen] / Yk[seen])
        xp, yp = normalised_xy(px, K)
        xq, yq = normalised_xy(q, K)
        A = vignette_basis(xp, yp) - vignette_basis(xq, yq)
        r = d - A @ self.coef
        inl = np.abs(r - np.median(r)) < _OUTLIER_EV
        A, d = A[inl], d[inl]
        A, d = A - A.mean(0), d - d.mean()  # the two exposures' difference out
        keep = 1.0 - 1.0 / self.params.vignette_frames
        self._AtA = keep * self._AtA + A.T @ A
        self._Atb = keep * self._Atb + A.T @ d
        cover = np.histogram2d(yp[inl], xp[inl], bins=3, range=[[-1, 1], [-1, 1]])[0]
        self._cover = keep * self._cover + cover
        self._solve()

    def _solve(self) -> None:
        """The polynomial from the sums, once every ninth of the image holds ``vignette_min_cell`` pairs; kept only
        when plausible (a corner within 2 stops darker and half a stop brighter than the centre)."""
        if self._cover.min() < self.params.vignette_min_cell:
            return
        coef = np.linalg.solve(self._AtA + 1e-6 * np.trace(self._AtA) * np.eye(5), self._Atb)
        corner = float(vignette_basis(np.ones(1), np.ones(1))[0] @ coef)
        if -2.0 < corner < 0.5:
            self.coef = coef

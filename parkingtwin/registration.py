"""A frame's pose registered to the map's static model: point-to-plane ICP of its depth against the model.

A robot's odometry drifts (about 1 % of the distance driven); the model it is fused into is known exactly: floor,
walls, columns and ceiling from the map. So before a frame is fused, its depth is registered to the model:

- **Data association** by projection (KinectFusion's): the model is ray cast at the pose guessed, on a grid of about
  ``width_px`` columns, and each depth pixel is paired with the plane of the face its ray meets.
- **Robust to what the model lacks**: pairs farther than a gate from their plane are dropped (a parked car's body
  stands 0.2 m and more above the floor in front of it; the gate closes from ``gate_m`` to ``final_gate_m`` over the
  iterations) and the rest weighted by Geman-McClure and by the depth's noise (which grows with the square of the
  distance in a stereo camera).
- **The painted lines of the map**: a floor and the walls far behind parked cars constrain height, roll and pitch
  well and the position along an aisle hardly at all. Car parks paint their spaces' outlines where the map has the
  spaces, so the floor's bright thin lines (a white top-hat of the frame's luminance, relative to its surroundings so
  that no exposure is needed) are paired with the nearest outline within the gate, as points on a vertical plane
  through the outline: the same residual, one solver, the markings' pairs weighing ``marking_share`` of the whole
  (a few hundred line pixels against ten thousand of floor and walls), and with ``markings_fill_only`` only in the
  directions the structure leaves unconstrained (a line's pixels are a noisier cue than a wall's: 0.2-0.3 deg of
  heading a frame on the demo lot, against 0.05 from the structure). Their points are the rays' hits on the floor
  plane (exact for the horizontal motions they constrain), where the depth agrees with the floor (a white car is no
  line).
- **Gauss-Newton on SE(3)**, the rotation about the camera's centre (so that a floor's far corner does not make the
  rotation ill-conditioned) and scaled by ``lever_m`` against the translation. A tracked frame's guess is
  millimetres off, so the model is cast once and the gates' ``iterations`` run on those pairs; a guess far off (a
  robot's first frame) is cast again whenever the pose has moved ``recast_m`` and iterated on while a step exceeds
  ``converged_m``, up to ``max_iterations``.
- **Only what the data constrains**: a frame that sees a floor and one blank wall says nothing about the motion
  along the wall. The update is solved in the eigenbasis of the normalised information matrix and set to zero along
  the directions whose eigenvalue is below ``min_information`` (Zhang, Kaess and Singh 2016, "On degeneracy of
  optimization-based state estimation"); those keep the odometry's guess.
- **Refused** when too few pixels pair up or the correction exceeds ``max_step_m`` / ``max_step_deg`` from the guess:
  the guess stands and the reason is reported.

The uncertainty reported is the covariance of the fit (the residuals' variance times the inverse information, in the
constrained directions): ``sigma_m`` and ``sigma_deg``, their largest standard deviations.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import cv2
import numpy as np
from scipy.spatial import cKDTree
from scipy.stats import chi2

from .camera import Intrinsics, camera_rays
from .geometry.raycast import StaticRaycaster
from .params import RegistrationParams

__all__ = ["MarkingLines", "PoseTrack", "Registration", "RegistrationOutcome", "marking_pixels", "pose_step",
           "register_frame", "sample_depth"]


class RegistrationOutcome(enum.StrEnum):
    """What became of a frame's registration."""

    CORRECTED = "corrected"  # the pose moved to fit the model (in the constrained directions)
    TOO_FEW_PIXELS = "too_few_pixels"  # too little of the depth fits the model near the guess: the guess stands
    TOO_FAR = "too_far"  # the fit wanted to move the pose farther than a frame's drift can be: the guess stands
    UNCONSTRAINED = "unconstrained"  # no direction was constrained
    INCONSISTENT = "inconsistent"  # the fit disagrees with the camera's track beyond both their uncertainties
    BETWEEN = "between"  # not registered (``every_frames``): the odometry corrected as the last registered frame was


@dataclass(frozen=True)
class Registration:
    """The outcome of :func:`register_frame`: ``T_wc`` (4, 4) the pose to fuse at; ``step_m`` and ``step_deg`` how
    far it moved from the guess; ``constrained`` the directions of SE(3) the frame fixed (0..6); ``sigma_m`` /
    ``sigma_deg`` the fit's largest standard deviations in them; ``pixels`` the pairs used (``markings`` of them on
    painted lines), ``rms_m`` their weighted residual after the fit; ``iterations`` and ``casts`` of the model the
    fit took."""

    T_wc: np.ndarray
    outcome: RegistrationOutcome
    step_m: float = 0.0
    step_deg: float = 0.0
    constrained: int = 0
    sigma_m: float = 0.0
    sigma_deg: float = 0.0
    pixels: int = 0
    markings: int = 0
    rms_m: float = 0.0
    iterations: int = 0
    casts: int = 0
    # (6, 6) the fit's normalised information in the constrained directions (rotation times lever_m, translation;
    # zero where unconstrained): what :class:`PoseTrack` weighs the fit by
    information: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))

    def figures(self) -> dict:
        return {"outcome": str(self.outcome), "step_m": round(self.step_m, 4), "step_deg": round(self.step_deg, 4),
                "constrained": self.constrained, "sigma_m": round(self.sigma_m, 5),
                "sigma_deg": round(self.sigma_deg, 5), "pixels": self.pixels, "markings": self.markings,
                "rms_m": round(self.rms_m, 4), "iterations": self.iterations, "casts": self.casts}


class MarkingLines:
    """The map's painted lines (the spaces' outlines) as samples every ``step_m`` along them, each with the
    horizontal unit normal of its line, for nearest-line look-ups."""

    def __init__(self, polygons: list[np.ndarray], step_m: float = 0.05) -> None:
        """polygons: (N_k, 2) world metres each (the outline is closed here)."""
        points, normals = [np.zeros((0, 2))], [np.zeros((0, 2))]
        for poly in polygons:
            ring = np.asarray(poly, np.float64)[:, :2]
            for a, b in zip(ring, np.roll(ring, -1, axis=0), strict=True):
                length = float(np.linalg.norm(b - a))
                if length < 1e-6:
                    continue
                n = max(1, int(length / step_m))
                points.append(a + ((np.arange(n) + 0.5) / n)[:, None] * (b - a))
                d = (b - a) / length
                normals.append(np.tile([-d[1], d[0]], (n, 1)))
        self.points, self.normals = np.concatenate(points), np.concatenate(normals)
        self.tree = cKDTree(self.points) if len(self.points) else None

    def planes(self, xy: np.ndarray, gate: float) -> tuple[np.ndarray, np.ndarray]:
        """For points ``xy`` (N, 2) world metres: which have a line within ``gate`` metres (N,) bool, and the
        vertical planes through those lines (M, 4): unit normal and offset, n . x = c."""
        if self.tree is None or not len(xy):
            return np.zeros(len(xy), bool), np.zeros((0, 4))
        dist, idx = self.tree.query(xy, distance_upper_bound=gate)
        ok = np.isfinite(dist)
        n = self.normals[idx[ok]]
        c = np.einsum("ij,ij->i", n, self.points[idx[ok]])
        return ok, np.concatenate([n, np.zeros((len(n), 1)), c[:, None]], 1)


def marking_pixels(rgb: np.ndarray, p: RegistrationParams) -> np.ndarray:
    """(M,) flat indices of the pixels of ``rgb`` (H, W, 3) uint8 that look like paint: brighter than their
    surroundings by ``marking_contrast`` of the surroundings' level (a white top-hat over ``marking_px`` pixels; a
    ratio, so the camera's exposure does not matter)."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (p.marking_px, p.marking_px))
    opened = cv2.morphologyEx(grey, cv2.MORPH_OPEN, kernel)
    return np.flatnonzero((grey.astype(np.int16) - opened) > p.marking_contrast * np.maximum(opened, 8))


def sample_depth(depth: np.ndarray, K: Intrinsics, width_px: int) -> tuple[np.ndarray, Intrinsics]:
    """Every ``s``-th pixel of ``depth`` (H, W) float32 metres, ``s`` so that about ``width_px`` columns remain,
    and the camera of that grid (pixel ``(u, v)`` of it is pixel ``(s u, s v)`` of the frame)."""
    s = max(1, int(round(depth.shape[1] / max(width_px, 1))))
    d = np.ascontiguousarray(depth[::s, ::s])
    return d, Intrinsics(K.fx / s, K.fy / s, K.cx / s, K.cy / s, d.shape[1], d.shape[0])


def _exp_so3(w: np.ndarray) -> np.ndarray:
    """The rotation (3, 3) of axis-angle ``w`` (3,) radians."""
    return cv2.Rodrigues(np.asarray(w, np.float64).reshape(3, 1))[0]


def _log_so3(R: np.ndarray) -> np.ndarray:
    """The axis-angle (3,) radians of rotation ``R`` (3, 3)."""
    return cv2.Rodrigues(np.asarray(R, np.float64))[0].reshape(3)


def _pairs(rc: StaticRaycaster, d: np.ndarray, Ks: Intrinsics, T: np.ndarray, p: RegistrationParams
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The depth pixels' points in the camera (N, 3) metres, their depths (N,) and the model planes their rays meet
    at pose ``T`` (N, 4): unit normal and offset, n . x = c."""
    hit = rc.render(Ks, T, stride=4)
    face = hit["face"].reshape(-1)
    z = d.reshape(-1)
    ok = np.flatnonzero((z > 0) & (z < p.max_depth_m) & (face >= 0))
    P = camera_rays(Ks)[ok] * z[ok, None]
    return P.astype(np.float64), z[ok].astype(np.float64), rc.face_plane[face[ok]].astype(np.float64)


def _floor_depth(px: np.ndarray, K: Intrinsics, T: np.ndarray) -> np.ndarray:
    """(M,) z-depth metres at which the rays of pixels ``px`` (M,) flat meet the floor (z = 0) at pose ``T``; 0
    where a ray does not go down."""
    d = camera_rays(K)[px] @ T[:3, :3].T.astype(np.float32)
    down = d[:, 2] < -1e-3
    return np.where(down, -T[2, 3] / np.where(down, d[:, 2], -1.0), 0.0)


def _on_floor(px: np.ndarray, depth: np.ndarray, K: Intrinsics, T: np.ndarray, p: RegistrationParams
              ) -> np.ndarray:
    """Those of pixels ``px`` (flat) whose depth lies on the floor at pose ``T`` (nearer than
    ``marking_depth_m``)."""
    t = _floor_depth(px, K, T)
    z = depth.reshape(-1)[px]
    return px[(t > 0) & (t < p.marking_depth_m) & (np.abs(z - t) < p.gate_m + 0.03 * t)]


def _marking_pairs(px: np.ndarray, K: Intrinsics, T: np.ndarray, lines: MarkingLines, gate: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The marking pixels ``px`` (flat) as camera points on the floor (M, 3), their depths (M,) and the vertical
    planes of the outlines within ``gate`` of them (M, 4)."""
    P = camera_rays(K)[px].astype(np.float64) * _floor_depth(px, K, T)[:, None]
    xy = P @ T[:2, :3].T + T[:2, 3]
    ok, planes = lines.planes(xy, gate)
    return P[ok], P[ok, 2], planes


def _solve(H: np.ndarray, g: np.ndarray, floor: float) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    """The Gauss-Newton step (6,) of ``H x = -g`` in the directions whose eigenvalue is at least ``floor``, the
    pseudo-inverse (6, 6) there, how many directions those are and ``H`` (6, 6) in them only."""
    lam, V = np.linalg.eigh(H)
    keep = lam >= floor
    inv = (V[:, keep] / lam[keep]) @ V[:, keep].T
    return -inv @ g, inv, int(keep.sum()), (V[:, keep] * lam[keep]) @ V[:, keep].T


class _Pairs(NamedTuple):
    """The fit's pairs, by column (a row per coordinate, so that the arithmetic runs over contiguous rows): the
    points in the camera ``P`` (3, N) metres, the unit normals ``n`` (3, N) and offsets ``c`` (N,) of their planes
    (n . x = c), the depth's weight ``zw`` (N,); the first ``m`` the structure's, the rest the markings'."""

    P: np.ndarray
    n: np.ndarray
    c: np.ndarray
    zw: np.ndarray
    m: int


def _by_column(P: np.ndarray, z: np.ndarray, planes: np.ndarray, m: int, p: RegistrationParams) -> _Pairs:
    """The pairs ``P`` (N, 3), ``z`` (N,), ``planes`` (N, 4) by column, with the depth's weight (its noise grows as
    z^2 in a stereo camera)."""
    return _Pairs(np.ascontiguousarray(P.T), np.ascontiguousarray(planes[:, :3].T), planes[:, 3].copy(),
                  1.0 / (1.0 + (z / p.noise_depth_m) ** 2) ** 2, m)


def _gauss_newton(pairs: _Pairs, T: np.ndarray, gate: float, p: RegistrationParams) -> tuple[np.ndarray, dict]:
    """One robust Gauss-Newton step from pose ``T`` (the markings' pairs weigh ``marking_share`` of the whole): the
    new pose and the fit's figures (pairs used, the information's constrained directions and the covariance)."""
    R, o = T[:3, :3], T[:3, 3]
    Q, n, m = R @ pairs.P, pairs.n, pairs.m  # the points relative to the camera's centre, in world axes
    r = (n * Q).sum(0) + (o @ n - pairs.c)
    near = np.abs(r) < gate
    scale = gate / 3.0
    w = near * ((scale**2 / (scale**2 + r**2)) ** 2) * pairs.zw  # Geman-McClure
    w_mark, w_rest = float(w[m:].sum()), float(w[:m].sum())
    if w_mark > 0 and w_rest > 0:  # the markings' pairs weigh marking_share of the whole, however few they are
        w[m:] *= p.marking_share / (1.0 - p.marking_share) * w_rest / w_mark
    J = np.empty((6, len(r)))  # d r / d (rotation * lever, translation), by column
    np.subtract(Q[1] * n[2], Q[2] * n[1], out=J[0])
    np.subtract(Q[2] * n[0], Q[0] * n[2], out=J[1])
    np.subtract(Q[0] * n[1], Q[1] * n[0], out=J[2])
    J[:3] /= p.lever_m
    J[3:] = n
    sw = max(float(w.sum()), 1e-12)
    Jw = J * (w / sw)
    H, g = Jw[:, :m] @ J[:, :m].T, Jw[:, :m] @ r[:m]
    H_mark, g_mark = Jw[:, m:] @ J[:, m:].T, Jw[:, m:] @ r[m:]
    if p.markings_fill_only:  # the markings count only where the structure is blind
        lam, V = np.linalg.eigh(H)
        blind = V[:, lam < p.min_information]
        proj = blind @ blind.T
        H_mark, g_mark = proj @ H_mark @ proj, proj @ g_mark
    x, inv, dims, kept = _solve(H + H_mark, g + g_mark, p.min_information)
    out = T.copy()
    out[:3, :3] = _exp_so3(x[:3] / p.lever_m) @ R
    out[:3, 3] = o + x[3:]
    var = float((w * r**2).sum() / sw)
    cov = inv * var / max(float(near.sum()), 1.0)
    return out, {"pixels": int(near.sum()), "markings": int(near[m:].sum()), "dims": dims,
                 "rms": np.sqrt(var), "cov": cov, "information": kept}


def pose_step(T0: np.ndarray, T: np.ndarray) -> tuple[float, float]:
    """How far pose ``T`` (4, 4) is from ``T0`` (4, 4): metres and degrees."""
    dR = T[:3, :3] @ T0[:3, :3].T
    angle = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0)))
    return float(np.linalg.norm(T[:3, 3] - T0[:3, 3])), float(angle)


def _all_pairs(rc: StaticRaycaster, d: np.ndarray, Ks: Intrinsics, T: np.ndarray, p: RegistrationParams,
               marks: tuple | None, gate: float) -> _Pairs:
    """The structure's pairs and, with ``marks`` (the frame's camera, marking pixels, lines), the markings'
    (appended)."""
    P, z, planes = _pairs(rc, d, Ks, T, p)
    m = len(z)
    if marks is not None:
        K, px, lines, stride = marks
        Pm, zm, pm = _marking_pairs(px, K, T, lines, gate)
        # fewer: a blurred frame's glints, not its lines (counted in the frame's pixels, not the subsample's)
        if len(zm) * stride >= p.min_marking_share * K.width * K.height:
            P, z, planes = np.concatenate([P, Pm]), np.concatenate([z, zm]), np.concatenate([planes, pm])
    return _by_column(P, z, planes, m, p)


def _marks(rgb: np.ndarray, depth: np.ndarray, K: Intrinsics, T: np.ndarray, lines: MarkingLines,
           p: RegistrationParams) -> tuple[Intrinsics, np.ndarray, MarkingLines, int]:
    """The frame's marking pixels on the floor at pose ``T``, at most ``max_marking_pixels`` of them (one in
    ``stride``, evenly), and ``stride``."""
    px = _on_floor(marking_pixels(rgb, p), depth, K, T, p)
    stride = max(1, len(px) // p.max_marking_pixels + 1)
    return K, px[::stride], lines, stride


def register_frame(depth: np.ndarray, K: Intrinsics, T_guess: np.ndarray, rc: StaticRaycaster,
                   p: RegistrationParams, rgb: np.ndarray | None = None, lines: MarkingLines | None = None
                   ) -> Registration:
    """Register a frame's depth to the static model ``rc`` from the pose ``T_guess`` (see the module).

    Args:
        depth: (H, W) float32 metres, 0 where invalid. K: its camera. T_guess: (4, 4) camera-to-world, the pose to
            start from (the odometry's, corrected by the frames before). rgb: (H, W, 3) uint8, the frame's colour,
            and ``lines``, the map's painted lines: both given, the floor's markings are registered too.
    """
    if depth.shape != (K.height, K.width) or (rgb is not None and rgb.shape != (K.height, K.width, 3)):
        raise ValueError(f"depth {depth.shape} / rgb {None if rgb is None else rgb.shape} is not the camera's "
                         f"{K.height} x {K.width}")
    d, Ks = sample_depth(depth, K, p.width_px)
    marks = None
    if lines is not None and rgb is not None and p.marking_share > 0 and len(lines.points):
        marks = _marks(rgb, depth, K, T_guess, lines, p)
    T, fit, cast, step, casts, k = T_guess.copy(), None, None, np.inf, 0, 0
    gates = np.geomspace(p.gate_m, min(p.final_gate_m, p.gate_m), p.iterations)
    while k < max(p.iterations, p.max_iterations) and (k < p.iterations or step >= p.converged_m):
        # past the gates' schedule, on until the steps are small
        if cast is None or _moved(cast, T, p) > p.recast_m:  # pairs from the pose reached
            pairs, cast, casts = _all_pairs(rc, d, Ks, T, p, marks, float(gates[0])), T, casts + 1
        if len(pairs.c) < p.min_pixels:
            break
        T_next, fit = _gauss_newton(pairs, T, float(gates[min(k, len(gates) - 1)]), p)
        T, step, k = T_next, _moved(T, T_next, p), k + 1
        if fit["pixels"] < p.min_pixels:
            break
    return dataclasses.replace(_outcome(T_guess, T, fit, p), iterations=k, casts=casts)


def _moved(T0: np.ndarray, T: np.ndarray, p: RegistrationParams) -> float:
    """How far pose ``T`` (4, 4) is from ``T0`` (4, 4) in metres, a radian counting ``lever_m``."""
    m, deg = pose_step(T0, T)
    return m + np.radians(deg) * p.lever_m


def _outcome(T_guess: np.ndarray, T: np.ndarray, fit: dict | None, p: RegistrationParams) -> Registration:
    """The registration as reported: the fit's pose, or the guess where the fit is refused."""
    if fit is None or fit["pixels"] < p.min_pixels:
        return Registration(T_guess.copy(), RegistrationOutcome.TOO_FEW_PIXELS, pixels=fit["pixels"] if fit else 0)
    if fit["dims"] == 0:
        return Registration(T_guess.copy(), RegistrationOutcome.UNCONSTRAINED, pixels=fit["pixels"])
    step_m, step_deg = pose_step(T_guess, T)
    cov = fit["cov"]
    figures = {"constrained": fit["dims"], "pixels": fit["pixels"], "markings": fit["markings"],
               "rms_m": float(fit["rms"]), "information": fit["information"],
               "sigma_m": float(np.sqrt(max(np.linalg.eigvalsh(cov[3:, 3:]).max(), 0.0))),
               "sigma_deg": float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(cov[:3, :3]).max(), 0.0)) / p.lever_m))}
    if step_m > p.max_step_m or step_deg > p.max_step_deg:
        return Registration(T_guess.copy(), RegistrationOutcome.TOO_FAR, step_m, step_deg, **figures)
    return Registration(T, RegistrationOutcome.CORRECTED, step_m, step_deg, **figures)


class PoseTrack:
    """One camera's odometry corrected to the map, frame by frame: a Kalman filter on the correction.

    The odometry is precise from frame to frame and drifts over distance; a frame's registration is unbiased but
    noisy (the map's own error, the depth's noise) and blind in the directions it does not constrain. So the
    correction ``C`` (4, 4, world from odometry) is carried from frame to frame with a covariance that grows with the
    distance driven (``odometry_sigma_m`` and ``odometry_sigma_deg`` per square-root metre) and is updated by each
    registration with the information its fit has, ``information / map_sigma_m**2`` (a fully constrained direction
    is known to the map's accuracy). An odometry's drift is mostly a bias (a scale error, a heading that creeps), so
    the correction's rate per metre driven is a state too (``drift_rate_sigma``): between fits the correction moves
    on at that rate, and the fits estimate it, instead of a random walk that lags behind the drift. Memory: one 4 x 4,
    one 6-vector and one 12 x 12 per camera (6 x 6 without the rate)."""

    def __init__(self, p: RegistrationParams) -> None:
        self.C = np.eye(4)
        # the first pose: where the robot was told it starts (a --first-pose, a world-from-odom), that well
        pose = np.r_[np.full(3, (np.radians(p.initial_sigma_deg) * p.lever_m) ** 2), np.full(3, p.initial_sigma_m**2)]
        self.cov = np.diag(np.r_[pose, np.full(6, p.initial_drift_rate**2)] if p.drift_rate_sigma > 0 else pose)
        # the correction's change per metre driven (rotation times lever_m in world axes, translation in the camera's);
        # empty without the rate
        self.rate = np.zeros(6 if p.drift_rate_sigma > 0 else 0)
        self.last: np.ndarray | None = None  # the last frame's odometry position
        self.last_seq: int | None = None  # ... and its sequence number
        self.rejected = 0  # fits in a row that disagreed with the track
        self.frames = 0

    def behind(self, seq: int) -> bool:
        """Whether frame ``seq`` is older than the last the track took (a robot's resend, a frame that came late):
        such a frame is registered from the track's correction but moves nothing of it, since the distance from the
        last frame is not the distance driven since (the drift's rate would carry the correction that far)."""
        return self.last_seq is not None and seq <= self.last_seq

    def follow(self, seq: int, T_odom: np.ndarray, fit: Callable[[np.ndarray], Registration],
               p: RegistrationParams) -> Registration:
        """Frame ``seq``'s registration: ``fit`` (guess (4, 4) -> its :func:`register_frame`) from the odometry
        ``T_odom`` (4, 4) corrected as the last frame was (or the odometry carried, ``between``, where the frame is
        not :meth:`due`), weighed by :meth:`update`; ``T_wc`` is the pose to fuse at, ``step_m`` / ``step_deg`` the
        correction from the odometry. A frame :meth:`behind` the track is fused at its own fit and moves nothing."""
        if self.behind(seq):
            guess = self.C @ T_odom
            reg = fit(guess)
            T, accepted = (reg.T_wc, True) if reg.outcome is RegistrationOutcome.CORRECTED else (guess, False)
        else:
            guess = self.guess(T_odom, p, seq)
            reg = fit(guess) if self.due(p) else Registration(guess.copy(), RegistrationOutcome.BETWEEN)
            T, accepted = self.update(T_odom, guess, reg, p)
        outcome = reg.outcome if accepted or reg.outcome is not RegistrationOutcome.CORRECTED else \
            RegistrationOutcome.INCONSISTENT
        step_m, step_deg = pose_step(T_odom, T)
        return dataclasses.replace(reg, T_wc=T, outcome=outcome, step_m=step_m, step_deg=step_deg)

    def due(self, p: RegistrationParams) -> bool:
        """Whether the frame :meth:`guess` was just given for is one to register (one in ``every_frames``, the
        first included)."""
        return (self.frames - 1) % p.every_frames == 0

    def guess(self, T_odom: np.ndarray, p: RegistrationParams, seq: int | None = None) -> np.ndarray:
        """The pose (4, 4) to register from: the odometry ``T_odom`` (4, 4) of frame ``seq`` (None: unnumbered, no
        later frame is :meth:`behind` it) corrected as the last frame was; the covariance grown by the distance
        since."""
        step = 0.0 if self.last is None else float(np.linalg.norm(T_odom[:3, 3] - self.last))
        self.last = T_odom[:3, 3].copy()
        self.last_seq = seq
        self.frames += 1
        q = np.r_[np.full(3, (np.radians(p.odometry_sigma_deg) * p.lever_m) ** 2), np.full(3, p.odometry_sigma_m**2)]
        T = self.C @ T_odom
        if len(self.cov) == 12:  # the drift's rate carried the distance driven
            R = T[:3, :3].copy()  # the translation's rate in the camera's axes: a scale error is along its travel
            T[:3, :3] = _exp_so3(self.rate[:3] * step / p.lever_m) @ R
            T[:3, 3] += R @ self.rate[3:] * step
            self.C = T @ np.linalg.inv(T_odom)
            F = np.eye(12)
            F[:3, 6:9] = step * np.eye(3)
            F[3:6, 9:12] = step * R
            q = np.r_[q, np.full(6, p.drift_rate_sigma**2)]
            self.cov = F @ self.cov @ F.T
        self.cov = self.cov + np.diag(q * max(step, 1e-3))
        return T

    def update(self, T_odom: np.ndarray, guess: np.ndarray, reg: Registration, p: RegistrationParams
               ) -> tuple[np.ndarray, bool]:
        """The pose (4, 4) to fuse at: ``guess`` moved toward the registration's fit ``reg`` as far as its
        information weighs against the track's covariance; the correction kept for the next frame. False with the
        guess where the fit is refused, or where it disagrees with the track beyond both their uncertainties (a
        wrong match: an outline taken for its neighbour); after ``lost_after`` such frames in a row the track
        takes the next fit as if it started afresh."""
        T, accepted = guess.copy(), False
        if reg.outcome is RegistrationOutcome.CORRECTED:
            x = np.r_[_log_so3(reg.T_wc[:3, :3] @ guess[:3, :3].T) * p.lever_m, reg.T_wc[:3, 3] - guess[:3, 3]]
            info = reg.information / p.map_sigma_m**2
            if self._consistent(x, info, p):
                n = len(self.cov)
                H = np.eye(6, n)  # the fit sees the pose, not the drift's rate
                post = np.linalg.inv(np.linalg.inv(self.cov + 1e-12 * np.eye(n)) + H.T @ info @ H)
                d = post @ H.T @ info @ x
                T[:3, :3] = _exp_so3(d[:3] / p.lever_m) @ guess[:3, :3]
                T[:3, 3] = guess[:3, 3] + d[3:6]
                self.rate = self.rate + d[6:]  # empty without the rate
                self.cov, accepted = post, True
        self.C = T @ np.linalg.inv(T_odom)
        return T, accepted

    def _consistent(self, x: np.ndarray, info: np.ndarray, p: RegistrationParams) -> bool:
        """Whether the fit's step ``x`` (6,) agrees with the track: its Mahalanobis distance in the fit's
        constrained directions within the ``innovation_gate`` quantile of chi-square (the track reset after
        ``lost_after`` disagreements in a row)."""
        lam, V = np.linalg.eigh(info)
        V, lam = V[:, lam > 1e-9], lam[lam > 1e-9]
        if not len(lam):
            return False
        S = V.T @ self.cov[:6, :6] @ V + np.diag(1.0 / lam)
        xk = V.T @ x
        if float(xk @ np.linalg.solve(S, xk)) <= chi2.ppf(p.innovation_gate, len(lam)):
            self.rejected = 0
            return True
        self.rejected += 1
        if self.rejected >= p.lost_after:  # lost: the next fit is taken as a robot's first pose is
            fresh = PoseTrack(p)
            self.cov, self.rate = fresh.cov, fresh.rate
            self.rejected = 0
        return False

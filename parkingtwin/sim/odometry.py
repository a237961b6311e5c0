"""Odometry as robots have it: the poses a robot would write, drifting away from the true ones.

A robot's pose comes from integrating its motion, so its errors grow with the distance driven: a scale error of the
wheels or of the visual scale, a heading error that then turns every later step, and slip in turns. Each model
integrates the true steps with those errors (the heading error rotates the later displacements, as it does in an
odometry), with one draw of the systematic errors per sequence and a random walk per metre:

- ``walk``: the earlier model, a random walk of 1 cm per square-root metre and 0.05 deg (milder than a robot's);
- ``vio``: visual-inertial odometry, about 1 % of the distance driven: 1 % scale, a heading bias of 0.01 deg per
  metre and a heading walk of 0.08 deg per square-root metre, a little height drift (on a 28 m straight: 1.1 % at
  the end, median of 30 draws; on a 200 m loop of four turns: 1.35 m at the worst and 1.7 deg);
- ``wheel``: wheel odometry: 2 % scale, 1 % of every turn lost to slip, a heading bias of 0.01 deg per metre (the
  200 m loop: 2.5 m at the worst and 3.4 deg).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

__all__ = ["Drift", "DriftModel", "DRIFT_MODELS", "drifting_poses", "drift_figures"]


class Drift(enum.StrEnum):
    """Which odometry a sequence's written poses come from."""

    NONE = "none"
    WALK = "walk"
    VIO = "vio"
    WHEEL = "wheel"


@dataclass(frozen=True)
class DriftModel:
    """Sigmas of the systematic errors (one draw per sequence) and of the walks (per square-root metre)."""

    scale: float = 0.0  # scale error of the distance driven (fraction)
    yaw_bias_deg_per_m: float = 0.0  # a constant heading rate error
    slip: float = 0.0  # the share of each turn the odometry misses (sign drawn once: a robot under- or over-steers)
    yaw_walk_deg: float = 0.0  # heading random walk, deg per square-root metre
    xy_walk_m: float = 0.0  # position random walk, metres per square-root metre
    z_walk_m: float = 0.0  # height random walk, metres per square-root metre
    heading_turns_steps: bool = True  # the heading error turns the later steps (false: the earlier walk model)


DRIFT_MODELS = {
    Drift.WALK: DriftModel(yaw_walk_deg=0.05, xy_walk_m=0.01, heading_turns_steps=False),
    Drift.VIO: DriftModel(scale=0.01, yaw_bias_deg_per_m=0.01, yaw_walk_deg=0.08, xy_walk_m=0.003, z_walk_m=0.002),
    Drift.WHEEL: DriftModel(scale=0.02, yaw_bias_deg_per_m=0.01, slip=0.01, yaw_walk_deg=0.03, xy_walk_m=0.002),
}


def _yaw(T: np.ndarray) -> float:
    """The heading of a camera pose (its optical axis in the ground plane), radians."""
    return float(np.arctan2(T[1, 2], T[0, 2]))


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def drifting_poses(poses: list[np.ndarray], drift: Drift | str, rng: np.random.Generator) -> list[np.ndarray]:
    """The poses an odometry of model ``drift`` would write along the true camera poses ``poses`` ((4, 4) T_wc
    each, metres); the first is exact (the robot starts where it was told)."""
    drift = Drift(drift)
    if drift is Drift.NONE:
        return [T.copy() for T in poses]
    m = DRIFT_MODELS[drift]
    scale = 1.0 + rng.normal(0.0, m.scale)
    bias = np.radians(rng.normal(0.0, m.yaw_bias_deg_per_m))
    slip = m.slip * rng.choice([-1.0, 1.0])
    out, p, heading = [poses[0].copy()], poses[0][:3, 3].astype(np.float64).copy(), 0.0
    for prev, T in zip(poses[:-1], poses[1:], strict=True):
        d = T[:3, 3] - prev[:3, 3]
        root = np.sqrt(max(float(np.linalg.norm(d[:2])), 1e-9))
        turn = (_yaw(T) - _yaw(prev) + np.pi) % (2 * np.pi) - np.pi
        step = _rz(heading) @ d * scale if m.heading_turns_steps else d.copy()
        heading += bias * root**2 + slip * turn + np.radians(rng.normal(0.0, m.yaw_walk_deg)) * root
        p = p + step + np.r_[rng.normal(0.0, m.xy_walk_m * root, 2), rng.normal(0.0, m.z_walk_m * root)]
        N = T.copy()
        N[:3, :3] = _rz(heading) @ T[:3, :3]
        N[:3, 3] = p
        out.append(N)
    return out


def drift_figures(true: list[np.ndarray], written: list[np.ndarray]) -> dict:
    """How far the written poses drift from the true ones: at the end and at the worst, in metres, per cent of the
    distance driven and degrees of heading."""
    t = np.array([T[:3, 3] for T in true])
    e = np.linalg.norm(np.array([W[:3, 3] for W in written]) - t, axis=1)
    yaw = np.array([(_yaw(W) - _yaw(T) + np.pi) % (2 * np.pi) - np.pi for T, W in zip(true, written, strict=True)])
    route = float(np.linalg.norm(np.diff(t[:, :2], axis=0), axis=1).sum())
    return {"end_m": round(float(e[-1]), 4), "max_m": round(float(e.max()), 4),
            "end_percent": round(100 * float(e[-1]) / max(route, 1e-9), 3),
            "end_yaw_deg": round(float(np.degrees(yaw[-1])), 3),
            "max_yaw_deg": round(float(np.degrees(np.abs(yaw).max())), 3)}

"""Depth from one camera seen by another: each depth pixel lifted to 3D, moved by the rigid transform between the
cameras and projected, the nearest surface kept where several land on one pixel."""

from __future__ import annotations

import numpy as np

from parkingtwin.camera import Intrinsics

__all__ = ["register_depth"]


def register_depth(depth: np.ndarray, K_depth: Intrinsics, K_colour: Intrinsics, T_cd: np.ndarray) -> np.ndarray:
    """(Hc, Wc) float32 metres in the colour camera, 0 where no depth pixel lands.

    Args:
        depth: (Hd, Wd) float32 metres in the depth camera, 0 invalid. K_depth, K_colour: pinhole cameras.
        T_cd: (4, 4) colour-from-depth, both OpenCV optical frames.
    """
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    P = np.stack([(u - K_depth.cx) / K_depth.fx * z, (v - K_depth.cy) / K_depth.fy * z, z])
    Q = T_cd[:3, :3] @ P + T_cd[:3, 3:4]
    zc = Q[2]
    front = zc > 1e-6
    uc = np.rint(K_colour.fx * Q[0, front] / zc[front] + K_colour.cx).astype(np.int64)
    vc = np.rint(K_colour.fy * Q[1, front] / zc[front] + K_colour.cy).astype(np.int64)
    zc = zc[front]
    inside = (uc >= 0) & (uc < K_colour.width) & (vc >= 0) & (vc < K_colour.height)
    flat = vc[inside] * K_colour.width + uc[inside]
    out = np.full(K_colour.width * K_colour.height, np.inf)
    np.minimum.at(out, flat, zc[inside])
    out[~np.isfinite(out)] = 0.0
    return out.reshape(K_colour.height, K_colour.width).astype(np.float32)

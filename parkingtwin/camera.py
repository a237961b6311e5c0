"""Cameras: pinhole intrinsics, poses, rays and projection in the one convention of DESIGN.md.

Camera frame: OpenCV (x right, y down, z forward). Poses: ``T_wc`` (4, 4) camera-to-world. Pixel centres at integer
coordinates. Depth: z-depth in metres.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

__all__ = ["intrinsics_fault", "Intrinsics", "look_at", "yaw_pose", "pixel_rays", "ray_directions", "camera_rays"]


@dataclass(frozen=True)
class Intrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @staticmethod
    def zed(width: int = 1280, height: int = 720) -> "Intrinsics":
        """ZED-like rectified intrinsics (about 90 deg horizontal field of view at 1280 x 720), scaled to the size."""
        f = 700.0 * width / 1280.0  # square pixels
        return Intrinsics(f, f, (width - 1) / 2, (height - 1) / 2, width, height)

    def scaled(self, width: int, height: int) -> "Intrinsics":
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, width, height
        )


_FOV_DEG = (1.0, 179.0)  # a camera's field of view is within this, or its focal length is not in pixels


def intrinsics_fault(fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> str | None:
    """Why (fx, fy, cx, cy) is not a pinhole camera for a width x height image, or None.

    Focal lengths must give a field of view of 1-179 degrees (an fx of 1e-6 or 1e9 is a unit mix-up, not a
    lens) and the principal point must lie on the image (within a pixel of it)."""
    v = np.array([fx, fy, cx, cy], float)
    if not np.isfinite(v).all() or width <= 0 or height <= 0:
        return f"fx, fy, cx, cy = {v.tolist()} for {width} x {height} are not finite positive sizes"
    lo, hi = (n / (2 * np.tan(np.radians(f / 2))) for n, f in ((1, _FOV_DEG[1]), (1, _FOV_DEG[0])))
    for name, f, n in (("fx", fx, width), ("fy", fy, height)):
        if not lo * n <= f <= hi * n:
            return (f"{name} = {f:g} px gives a field of view outside {_FOV_DEG[0]:g}-{_FOV_DEG[1]:g} deg for "
                    f"{n} pixels")
    if not (-1 <= cx <= width and -1 <= cy <= height):
        return f"the principal point ({cx:g}, {cy:g}) is off the {width} x {height} image"
    return None


def look_at(eye: np.ndarray, target: np.ndarray, up: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) ``T_wc`` of an OpenCV camera at ``eye`` looking at ``target`` with world ``up`` (3,) up."""
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = eye
    return T


def yaw_pose(xy: np.ndarray, yaw: float, height: float, pitch: float = 0.0) -> np.ndarray:
    """(4, 4) ``T_wc`` of a forward-looking camera at ``xy``, ``height`` m up, heading ``yaw`` rad (0 = +x), pitched
    ``pitch`` rad down."""
    forward = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), -np.sin(pitch)])
    eye = np.array([xy[0], xy[1], height])
    return look_at(eye, eye + forward)


@functools.lru_cache(maxsize=8)
def camera_rays(K: Intrinsics) -> np.ndarray:
    """(H*W, 3) float32 rays through the pixel centres in the camera frame, z = 1 (read-only, cached per camera)."""
    u, v = np.meshgrid(np.arange(K.width, dtype=np.float32), np.arange(K.height, dtype=np.float32))
    rays = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)], -1).reshape(-1, 3).astype(np.float32)
    rays.flags.writeable = False
    return rays


def ray_directions(K: Intrinsics, T_wc: np.ndarray) -> np.ndarray:
    """(H*W, 3) float32 world directions through every pixel centre, scaled so that ``t`` along them is z-depth."""
    return camera_rays(K) @ T_wc[:3, :3].T.astype(np.float32)


def pixel_rays(K: Intrinsics, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rays through every pixel centre.

    Returns:
        origins (H*W, 3) and directions (H*W, 3) float32 in world, scaled so that ``t`` along them is z-depth.
    """
    d_w = ray_directions(K, T_wc)
    o = np.broadcast_to(T_wc[:3, 3].astype(np.float32), d_w.shape)
    return np.ascontiguousarray(o), d_w

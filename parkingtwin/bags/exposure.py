"""A camera driver's own report of each frame's exposure, where it publishes one.

The RealSense ROS 2 wrapper (realsense2_camera) publishes, beside each stream, ``realsense2_camera_msgs/Metadata``
messages whose ``json_data`` carries the frame's metadata: ``actual_exposure`` and ``gain_level`` among them. Their
product is the light the sensor integrated, so a frame's exposure in stops relative to the recording's first
reported frame is ``log2(exposure * gain / first)``: what ``exposure.txt`` gives for a sim's folder. ZED's wrapper
publishes no per-frame exposure (its exposure is a node parameter): its frames are self-calibrated
(:mod:`parkingtwin.selfcal`).
"""

from __future__ import annotations

import json

import numpy as np

__all__ = ["METADATA_DEFINITION", "METADATA_TYPE", "exposure_of", "exposures_at"]

METADATA_TYPE = "realsense2_camera_msgs/msg/Metadata"
METADATA_DEFINITION = "std_msgs/Header header\nstring json_data\n"  # realsense2_camera_msgs/msg/Metadata.msg


def exposure_of(json_data: str) -> float:
    """The light a frame integrated (exposure times gain, the driver's units) from a Metadata message's
    ``json_data``; ValueError where it names no finite positive ``actual_exposure`` (a gain that is missing or
    not positive counts as 1)."""
    try:
        meta = json.loads(json_data)
    except (json.JSONDecodeError, TypeError) as exc:
        raise ValueError(f"json_data is not JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise ValueError("json_data is not a JSON object")
    exposure, gain = meta.get("actual_exposure"), meta.get("gain_level", 1)
    if isinstance(exposure, bool) or not isinstance(exposure, (int, float)) or not np.isfinite(exposure) \
            or exposure <= 0:
        raise ValueError(f"actual_exposure {exposure!r} is not a positive number")
    if isinstance(gain, bool) or not isinstance(gain, (int, float)) or not np.isfinite(gain) or gain <= 0:
        gain = 1
    return float(exposure) * float(gain)


def exposures_at(stamps: np.ndarray, reports: list[tuple[int, float]], tolerance_ns: int) -> np.ndarray:
    """(N,) float64 EV of the frames stamped ``stamps`` (N,) ns relative to the first frame reported: each frame's
    nearest report within ``tolerance_ns``; NaN where there is none. ``reports``: (stamp ns, exposure x gain)."""
    ev = np.full(len(stamps), np.nan)
    if not reports or not len(stamps):
        return ev
    order = sorted(reports)
    rs = np.array([r[0] for r in order], np.int64)
    rv = np.array([r[1] for r in order], np.float64)
    j = np.searchsorted(rs, stamps)
    lo, hi = np.clip(j - 1, 0, len(rs) - 1), np.clip(j, 0, len(rs) - 1)
    near = np.where(np.abs(rs[lo] - stamps) <= np.abs(rs[hi] - stamps), lo, hi)
    ok = np.abs(rs[near] - stamps) <= tolerance_ns
    if ok.any():
        ev[ok] = np.log2(rv[near[ok]] / rv[near[ok]][0])
    return ev

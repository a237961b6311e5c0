"""Every parameter checked where it enters (a TOML file, a CLI flag): its type, its range, its choices.

A wrong value is one :class:`InputError` naming the flag, or the file, section and key, and what it must be; the
commands exit 2 with it. Nothing is coerced but an integer where a float is asked for.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import types
import typing
from typing import Any

from .errors import InputError

__all__ = ["CHOICES", "RANGES", "check_params", "coerce"]

_POS, _NONNEG = (0.0, False, math.inf), (0.0, True, math.inf)
# (low, low included, high): every number is finite, and within this where named
RANGES: dict[str, tuple[float, bool, float]] = {
    # map
    "slot_width_m": (0.5, True, 20.0), "metres_per_unit": _POS, "wall_thickness_m": (0.01, True, 10.0),
    "outer_wall_thickness_m": (0.05, True, 10.0), "max_extent_m": (1.0, True, 50_000.0),
    "around_parking_m": (0.0, True, 10_000.0), "lane_reach_m": _NONNEG,
    # geometry: below these the rasters and sample grids do not fit a machine's memory for any real floor
    "voxel_m": (0.02, True, 2.0), "storey_height_m": (1.0, True, 20.0), "tau_m": _POS, "slab_m": _NONNEG,
    "simplify_m": _NONNEG, "floor_texel_m": (0.005, True, 1.0), "wall_texel_m": (0.005, True, 1.0),
    "ceiling_texel_m": (0.005, True, 2.0),
    "size_m": (2.0, True, 1024.0),
    # dynamic, fusion, weights, seams
    "normal_deg": (0.0, True, 90.0), "edge_m_per_px": _POS, "inconsistency_m": _POS, "dilate_px": _NONNEG,
    "silhouette_px": (0.0, True, 1000.0), "hole_enclosed": _POS, "hole_neck_px": (0.0, True, 1000.0),
    "glass_px": (0.0, True, 1000.0), "between_px": (0.0, True, 1000.0), "contact_m": (0.0, True, 1.0),
    "min_blob_px": _NONNEG, "grow_floor_m": _NONNEG, "mask_width_px": (1.0, True, 10_000.0),
    "static_depth_stride": (1.0, True, 64.0), "agree_m": _POS, "hole_window_px": (1.0, True, 1001.0),
    "hole_support": (0.0, True, 1.0),
    "max_width_px": _NONNEG, "ceiling_stride": (1.0, True, 64.0),
    "angle_full_deg": (0.0, True, 90.0), "angle_zero_deg": (0.0, False, 90.0),
    "ceiling_angle_zero_deg": (0.0, False, 90.0), "fallback_angle_zero_deg": (0.0, True, 90.0),
    "fallback_guard_px": _NONNEG, "distance_m": _POS, "quality_power": _NONNEG,
    "gradient_m_per_px": _POS, "sharp_scale": _POS, "variance_threshold": _NONNEG, "sigma_s_m": _POS,
    "sigma_c": _POS, "radius_sigmas": _POS, "chunk": (1.0, True, math.inf),
    "camera_height_m": (0.05, True, 20.0),
    # exposure
    "reference_grey": (0.001, True, 1.0), "min_shared": (1.0, True, math.inf), "min_twin_weight": _NONNEG,
    "max_samples": (100.0, True, math.inf), "vignette_frames": (1.0, True, math.inf),
    "vignette_pair_frames": (1.0, True, 1000.0), "prime_frames": _NONNEG, "vignette_min_cell": (1.0, True, math.inf),
    # registration
    "every_frames": (1.0, True, 1000.0), "width_px": (8.0, True, 10_000.0), "iterations": (1.0, True, 100.0),
    "max_iterations": (1.0, True, 100.0), "converged_m": _POS, "recast_m": _NONNEG,
    "gate_m": (0.01, True, 10.0), "final_gate_m": (0.01, True, 10.0), "max_depth_m": _POS, "noise_depth_m": _POS,
    "lever_m": _POS, "min_pixels": (6.0, True, math.inf), "min_information": _POS, "max_step_m": _POS,
    "max_step_deg": (0.0, False, 180.0), "marking_share": (0.0, True, 0.95), "marking_px": (3.0, True, 255.0),
    "marking_contrast": _POS, "marking_depth_m": _POS, "max_marking_pixels": (1.0, True, math.inf),
    "min_marking_share": (0.0, True, 1.0),
    "odometry_sigma_m": _POS, "odometry_sigma_deg": _POS, "map_sigma_m": _POS, "drift_rate_sigma": _NONNEG,
    "initial_drift_rate": _POS, "initial_sigma_m": _POS,
    "initial_sigma_deg": _POS, "innovation_gate": (0.0, False, 1.0), "lost_after": (1.0, True, 1e6),
    # service, occupancy
    "queue": (1.0, True, 100_000.0), "queue_mb": _POS, "queue_s": (0.0, True, 86_400.0),
    "bake_lag_s": (0.0, True, 86_400.0), "max_robots": (1.0, True, 100_000.0),
    "bake_every_s": (0.01, True, 86_400.0), "commit_every_s": (0.01, True, 86_400.0),
    "bake_share": (0.0, False, 1.0), "status_every_s": (0.01, True, 3600.0), "infer_every_s": (0.0, True, 86_400.0),
    "infer_starve_s": (0.0, True, 86_400.0), "neighbour_wait_s": (0.0, True, 86_400.0),
    "cache_mb": _POS, "max_pixels": (1.0, True, math.inf), "max_message_bytes": (1024.0, True, 2.0**31),
    "map_margin_m": _NONNEG, "store_retry_s": _NONNEG, "trajectory_step_m": _NONNEG,
    "trajectory_points": (1.0, True, 1_000_000.0),
    "min_view_share": (0.0, True, 1.0), "occupied_share": (0.0, True, 1.0), "max_range_m": _POS,
    "confirm_frames": (1.0, True, 1000.0),
}
CHOICES: dict[str, tuple[str, ...]] = {
    "units": ("auto", "local", "geodetic", "map"),
    "rule": ("paper", "paper_dilate", "edge_seeded", "core"),  # parkingtwin.dynamic.RULES
    "texture": ("png", "jpeg"),  # the live tiles' texture codec (tiles/export.py)
}


_KIND_WORDS = {float: "a number", int: "a whole number", bool: "true or false"}


def _kind(annotation: Any) -> tuple[type, bool]:
    """(base type, None allowed) of a field annotation: float, int, bool, str, tuple; ``X | None``."""
    args = typing.get_args(annotation)
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        base = next(a for a in args if a is not type(None))
        return _kind(base)[0], True
    return (typing.get_origin(annotation) or annotation), False


def _describe(low: float, closed: bool, high: float) -> str:
    lo = f"{'>=' if closed else '>'} {low:g}"
    return lo if high == math.inf else f"{lo} and <= {high:g}"


def _numbers(key: str, value: Any, name: str) -> tuple[float, ...]:
    """A tuple field: two increasing numbers [low, high], or for a box four [x0, y0, x1, y1] with x0 < x1, y0 < y1."""
    n = 4 if key == "bbox" else 2
    ok = isinstance(value, tuple) and len(value) == n and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
    if not ok or not all(value[k] < value[k + n // 2] for k in range(n // 2)):
        want = "four numbers [x0, y0, x1, y1] with x0 < x1 and y0 < y1" if n == 4 else \
            "two increasing numbers [low, high]"
        raise InputError(name, f"must be {want}, not {value!r}")
    return tuple(float(v) for v in value)


def coerce(cls: type, key: str, value: Any, name: str) -> Any:
    """``value`` for field ``key`` of the dataclass ``cls``, checked; ``name`` is what the error calls it."""
    hints = typing.get_type_hints(cls)
    kind, optional = _kind(hints[key])
    if value is None:
        if optional:
            return None
        raise InputError(name, "must be set")
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if kind is tuple and isinstance(value, list):
        value = tuple(value)
    if kind is tuple:
        return _numbers(key, value, name)
    if isinstance(kind, type) and issubclass(kind, enum.Enum):
        try:
            return kind(value)
        except ValueError:
            raise InputError(name, f"must be one of {', '.join(m.value for m in kind)}, not {value!r}") from None
    if not isinstance(value, kind) or (kind in (int, float) and isinstance(value, bool)):
        raise InputError(
            name,
            f"must be {_KIND_WORDS.get(kind, 'a string')}"
            f", not {value!r} ({type(value).__name__})",
        )
    if kind in (int, float):
        if not math.isfinite(value):
            raise InputError(name, f"must be a finite number, not {value!r}")
        if key in RANGES:
            low, closed, high = RANGES[key]
            if not ((value >= low if closed else value > low) and value <= high):
                raise InputError(name, f"must be {_describe(low, closed, high)}, not {value!r}")
    if key in CHOICES and value not in CHOICES[key]:
        raise InputError(name, f"must be one of {', '.join(CHOICES[key])}, not {value!r}")
    return value


def check_params(params: Any, source: str = "parameters", flags: dict[tuple[str, str], str] | None = None) -> Any:
    """Check every field of a :class:`~parkingtwin.params.Params` (and the relations between some); returns it.

    ``flags``: (section, key) -> the CLI flag that set it, so that the error names the flag, else
    ``source [section] key``."""
    flags = flags or {}
    for section in dataclasses.fields(params):
        sub = getattr(params, section.name)
        for f in dataclasses.fields(sub):
            name = flags.get((section.name, f.name), f"{source} [{section.name}] {f.name}")
            coerce(type(sub), f.name, getattr(sub, f.name), name)
    w = params.weights
    if not w.angle_full_deg < w.angle_zero_deg:
        raise InputError(flags.get(("weights", "angle_full_deg"), f"{source} [weights] angle_full_deg"),
                         f"must be below angle_zero_deg ({w.angle_zero_deg:g}), not {w.angle_full_deg:g}")
    mw = params.fusion.max_width_px
    if 0 < mw < 32:  # a frame binned to a few pixels has nothing left to fuse (1 px: an empty image)
        raise InputError(flags.get(("fusion", "max_width_px"), f"{source} [fusion] max_width_px"),
                         f"must be 0 (never bin) or at least 32 pixels, not {mw}")
    return params

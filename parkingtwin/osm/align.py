"""Dominant orientation: the peak of a length-weighted histogram of edge directions folded into [0, 90)."""

from __future__ import annotations

import numpy as np
import shapely

__all__ = ["dominant_angle", "edge_segments", "rotation_2d"]


def edge_segments(geoms: list) -> np.ndarray:
    """All boundary segments of polygons / lines in ``geoms`` as (N, 2, 2) float64."""
    rings = shapely.get_rings(
        np.asarray([g for g in geoms if g.geom_type.endswith("Polygon")] or [shapely.Point()], dtype=object)
    )
    lines = [g for g in geoms if g.geom_type.endswith("LineString")]
    parts = [r for r in list(rings) + lines if not r.is_empty]
    segs = []
    for coords in (shapely.get_coordinates(p) for p in parts):
        if len(coords) >= 2:
            segs.append(np.stack([coords[:-1], coords[1:]], 1))
    return np.concatenate(segs) if segs else np.zeros((0, 2, 2))


def dominant_angle(segments: np.ndarray, bin_deg: float = 0.5) -> float:
    """Dominant direction in degrees, in [0, 90): histogram peak refined by a weighted circular mean of 4*angle.

    Args:
        segments: (N, 2, 2) segment end points.
    """
    d = segments[:, 1] - segments[:, 0]
    length = np.hypot(d[:, 0], d[:, 1])
    angle = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 90.0
    hist, edges = np.histogram(angle, bins=round(90 / bin_deg), range=(0.0, 90.0), weights=length)
    # circular smoothing over neighbouring bins, so a peak split across two bins still wins
    smooth = hist + np.roll(hist, 1) + np.roll(hist, -1)
    peak = edges[np.argmax(smooth)] + bin_deg / 2
    near = np.abs(((angle - peak + 45.0) % 90.0) - 45.0) <= 2 * bin_deg
    phase = np.radians(4.0 * angle[near])
    mean = np.degrees(np.arctan2((length[near] * np.sin(phase)).sum(), (length[near] * np.cos(phase)).sum())) / 4.0
    return float(mean % 90.0)


def rotation_2d(theta_deg: float) -> np.ndarray:
    """(2, 2) counter-clockwise rotation by ``theta_deg``."""
    t = np.radians(theta_deg)
    return np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])

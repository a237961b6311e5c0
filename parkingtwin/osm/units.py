"""Map coordinates to metres: geodetic lat/lon to a local tangent plane, or unitless map units scaled from slots."""

from __future__ import annotations

import numpy as np
import shapely

__all__ = ["WGS84_A", "WGS84_E2", "geodetic_to_enu", "enu_to_geodetic", "median_short_side"]

WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3


def _ecef(lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
    lon, lat = np.radians(lon), np.radians(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    return np.stack([n * np.cos(lat) * np.cos(lon), n * np.cos(lat) * np.sin(lon), n * (1 - WGS84_E2) * np.sin(lat)], -1)


def _enu_rotation(lon0: float, lat0: float) -> np.ndarray:
    lo, la = np.radians(lon0), np.radians(lat0)
    return np.array([[-np.sin(lo), np.cos(lo), 0.0],
                     [-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)],
                     [np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)]])


def geodetic_to_enu(lonlat: np.ndarray, origin: tuple[float, float]) -> np.ndarray:
    """(N, 2) lon/lat degrees on the WGS84 ellipsoid -> (N, 2) east/north metres in the tangent plane at ``origin``."""
    p = _ecef(lonlat[:, 0], lonlat[:, 1]) - _ecef(np.array(origin[0]), np.array(origin[1]))
    return (p @ _enu_rotation(*origin).T)[:, :2]


def enu_to_geodetic(en: np.ndarray, origin: tuple[float, float], iterations: int = 3) -> np.ndarray:
    """Inverse of :func:`geodetic_to_enu` on the tangent plane (Newton steps; sub-millimetre for a car park)."""
    lon0, lat0 = origin
    guess = np.stack([lon0 + np.degrees(en[:, 0] / (WGS84_A * np.cos(np.radians(lat0)))),
                      lat0 + np.degrees(en[:, 1] / WGS84_A)], -1)
    for _ in range(iterations):
        err = geodetic_to_enu(guess, origin) - en
        guess = guess - np.stack([np.degrees(err[:, 0] / (WGS84_A * np.cos(np.radians(lat0)))),
                                  np.degrees(err[:, 1] / WGS84_A)], -1)
    return guess


def median_short_side(polygons: list) -> float:
    """Median short side of the minimum rotated rectangles of ``polygons`` (in their own units)."""
    rects = shapely.minimum_rotated_rectangle(np.asarray(polygons, dtype=object))
    c = np.stack([shapely.get_coordinates(r)[:4] for r in rects])  # (N, 4, 2)
    a = np.linalg.norm(c[:, 1] - c[:, 0], axis=1)
    b = np.linalg.norm(c[:, 2] - c[:, 1], axis=1)
    return float(np.median(np.minimum(a, b)))

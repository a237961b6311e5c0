"""Map coordinates to metres: metric local_x/local_y, geodetic lat/lon to a local tangent plane, or unitless map
units scaled from slots."""

from __future__ import annotations

import numpy as np
import shapely

from ..errors import MapError
from .xml import RawMap

__all__ = [
    "WGS84_A",
    "WGS84_E2",
    "ecef_from_enu",
    "enu_to_geodetic",
    "geodetic_to_enu",
    "median_short_side",
    "planar_coordinates",
]

WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3


def _ecef(lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
    lon, lat = np.radians(lon), np.radians(lat)
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    return np.stack(
        [n * np.cos(lat) * np.cos(lon), n * np.cos(lat) * np.sin(lon), n * (1 - WGS84_E2) * np.sin(lat)], -1
    )


def _enu_rotation(lon0: float, lat0: float) -> np.ndarray:
    lo, la = np.radians(lon0), np.radians(lat0)
    return np.array([[-np.sin(lo), np.cos(lo), 0.0],
                     [-np.sin(la) * np.cos(lo), -np.sin(la) * np.sin(lo), np.cos(la)],
                     [np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)]])


def ecef_from_enu(lon0: float, lat0: float, height_m: float = 0.0) -> np.ndarray:
    """(4, 4) from the east/north/up tangent frame at (lon0, lat0, height_m above the WGS84 ellipsoid) to ECEF
    metres."""
    r = _enu_rotation(lon0, lat0)  # rows: east, north, up in ECEF
    T = np.eye(4)
    T[:3, :3] = r.T
    T[:3, 3] = _ecef(np.array(lon0), np.array(lat0)) + height_m * r[2]
    return T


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


def _used_nodes(raw: RawMap, elements: list) -> np.ndarray:
    """Node indices of the elements' ways and of their relations' member ways."""
    ways = raw.way_by_id()
    parts = [e.obj.nodes for e in elements if e.kind == "way"]
    parts += [ways[ref].nodes for e in elements if e.kind == "rel" for kind, ref, _ in e.obj.members
              if kind == "way" and ref in ways]
    return np.unique(np.concatenate(parts)) if parts else np.zeros(0, np.int64)


def planar_coordinates(raw: RawMap, elements: list, units: str) -> tuple[str, np.ndarray, tuple | None, float]:
    """Every node of ``raw`` in one planar frame: ``(units, xy, origin_lonlat, close_tol)``.

    ``units``: ``auto`` (``local`` when every node the elements use carries ``local_x``/``local_y``, else the
    profile's, passed as ``auto:<profile units>``), ``local`` (those tags, metres), ``geodetic`` (east/north
    metres on the tangent plane at the centre of the used nodes) or ``map`` (the file's units). ``xy`` is
    (N, 2) float64 with NaN for nodes without coordinates; ``close_tol`` is the distance within which a way's
    ends are one point, in those units.
    """
    src = raw.source
    used = _used_nodes(raw, elements)
    local = raw.local_xy
    has_local = local is not None and len(used) > 0 and bool(np.isfinite(local[used]).all())
    if units.startswith("auto"):
        units = "local" if has_local else units.partition(":")[2]
    if units == "local":
        if not has_local:
            raise MapError("--units", "local: not every node of the map carries local_x/local_y tags",
                           "use --units auto, geodetic or map")
        return "local", local, None, 1e-3
    ll = raw.lonlat
    ok = used[np.isfinite(ll[used]).all(1)]
    if len(ok) < 2:
        raise MapError(src, "the map's nodes have no lat/lon coordinates",
                       "nodes need lat/lon, or local_x/local_y tags on every node")
    if units == "map":
        extent = float(np.ptp(ll[ok], axis=0).max())
        return "map", ll.copy(), None, extent * 1e-7
    if units != "geodetic":
        raise MapError("--units", f"unknown units {units!r}", "use auto, local, geodetic or map")
    outside = ok[(np.abs(ll[ok, 1]) > 90) | (np.abs(ll[ok, 0]) > 180)]
    if len(outside):
        k = outside[0]
        raise MapError(src, f"{len(outside)} of {len(ok)} nodes are outside lat/lon range (node {raw.node_ids[k]}: "
                       f"lat {ll[k, 1]:g}, lon {ll[k, 0]:g})", "pass --units map for a map in drawing units")
    lo, hi = ll[ok].min(0), ll[ok].max(0)
    origin = (float((lo[0] + hi[0]) / 2), float((lo[1] + hi[1]) / 2))
    xy = np.full_like(ll, np.nan)
    finite = np.isfinite(ll).all(1)
    finite &= (np.abs(ll[:, 1]) <= 90) & (np.abs(ll[:, 0]) <= 180)
    xy[finite] = geodetic_to_enu(ll[finite], origin)
    return "geodetic", xy, origin, 1e-3

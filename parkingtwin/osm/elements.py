"""One map element's geometry in the map's planar frame: ways as polygons or lines, areas assembled from member
ways, a parking space from its axis and width, a lanelet's centreline.

Each function returns the geometry, or ``None`` and says why in the :class:`~parkingtwin.osm.report.Report`.
Coordinates are (N, 2) float64 in the map's planar units, NaN for nodes without coordinates.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import LineString, MultiLineString, Polygon
from shapely.geometry.base import BaseGeometry

from ..shapes import as_multipolygon, polygon_parts
from .report import Report
from .xml import Relation, Way

__all__ = [
    "AREA_ROLES",
    "area_geometry",
    "is_area_relation",
    "lanelet_area",
    "lanelet_centreline",
    "one_polygon",
    "parse_width",
    "way_geometry",
    "width_rectangle",
]

AREA_ROLES = ("boundary", "floor", "parking_space", "column")  # an open way of these is a ring left unclosed
_SLIVER = 0.05  # parts of a space below this share of its area are slivers of a repair, not a second space


def _points(xy: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    c = xy[nodes]
    c = c[np.isfinite(c).all(1)]
    keep = np.ones(len(c), bool)
    keep[1:] = np.any(c[1:] != c[:-1], axis=1)  # repeated consecutive nodes
    return c[keep]


def _closed(c: np.ndarray, tol: float) -> bool:
    return len(c) >= 4 and float(np.linalg.norm(c[0] - c[-1])) <= tol


def _polygon(c: np.ndarray, role: str, eid: str, report: Report) -> BaseGeometry | None:
    poly = Polygon(c)
    if not poly.is_valid:
        poly = as_multipolygon(shapely.make_valid(poly))
        report.repair(role, eid, "self-intersecting; made valid")
    if poly.is_empty or poly.area <= 0:
        report.drop(role, eid, "encloses no area")
        return None
    return poly


def _retraced_line(c: np.ndarray) -> LineString:
    """A ring that retraces its own path (A B A): the path once."""
    half = (len(c) + 1) // 2
    if len(c) % 2 == 1 and np.array_equal(c, c[::-1]):
        return LineString(c[:half])
    return LineString(c)


def parse_width(tags: dict[str, str]) -> float | None:
    """A ``width`` tag in metres (``"2.5"``, ``"2.5 m"``), or None when absent or not a positive number."""
    text = tags.get("width", "").strip().removesuffix("m").strip()
    try:
        w = float(text)
    except ValueError:
        return None
    return w if np.isfinite(w) and w > 0 else None


def way_geometry(way: Way, role: str, xy: np.ndarray, tol: tuple[float, str], implicit_close: bool,
                 report: Report) -> BaseGeometry | None:
    """A way as a polygon (closed, or a ring the scheme closes implicitly) or a line.

    ``tol``: (the distance within which a way's ends are one point, its unit's name). An open way of an area role
    is closed (silently under ``implicit_close`` or ``area=yes``, else as a repair); a parking space drawn as an
    open way with a ``width`` tag is left as its axis line, for :func:`width_rectangle`.
    """
    eid = "w" + way.id
    c = _points(xy, way.nodes)
    if len(c) < 2:
        report.drop(role, eid, "fewer than two nodes with coordinates")
        return None
    if _closed(c, tol[0]):
        if role in ("lane", "marking", "wall") and Polygon(c).area == 0:
            return _retraced_line(c)  # drawn there and back (ICPARK's lane lines): a line, not an area
        return _polygon(c, role, eid, report)
    area_tagged = implicit_close or way.tags.get("area") == "yes" or way.tags.get("type") == "area"
    if role == "parking_space" and "width" in way.tags:
        if parse_width(way.tags) is None:
            report.drop(role, eid, f"width {way.tags['width']!r} is not a positive number of metres")
            return None
        return LineString(c)
    if role in AREA_ROLES or (role == "wall" and area_tagged):
        if len(c) < 3:
            if role in ("parking_space", "boundary", "floor"):
                report.drop(role, eid, "a line of two nodes, not an area (and no width tag)")
                return None
            return LineString(c)
        if not area_tagged:
            report.repair(role, eid, f"open ring closed (gap {float(np.linalg.norm(c[0] - c[-1])):.3g} {tol[1]})")
        return _polygon(np.vstack([c, c[:1]]), role, eid, report)
    return LineString(c)


def is_area_relation(rel: Relation) -> bool:
    """Whether a relation's members outline an area (multipolygon, area, boundary)."""
    return rel.tags.get("type") in ("multipolygon", "area", "boundary")


def _rings(lines: list[LineString], tol: float) -> list[np.ndarray]:
    """Member ways joined end to end into rings; a chain that stays open is closed (Lanelet2's areas need not
    repeat their first point)."""
    if not lines:
        return []
    merged = shapely.line_merge(MultiLineString(lines))
    out = []
    for part in getattr(merged, "geoms", [merged]):
        c = shapely.get_coordinates(part)
        if len(c) >= 3:
            out.append(c if _closed(c, tol) else np.vstack([c, c[:1]]))
    return out


def area_geometry(rel: Relation, ways: dict[str, Way], role: str, xy: np.ndarray, tol: float,
                  report: Report) -> BaseGeometry | None:
    """A multipolygon / area relation: outer rings less inner rings, each assembled from its member ways."""
    eid = "r" + rel.id
    lines: dict[str, list[LineString]] = {"outer": [], "inner": []}
    missing = 0
    for kind, ref, member_role in rel.members:
        if kind != "way":
            continue
        if ref not in ways:
            missing += 1
            continue
        c = _points(xy, ways[ref].nodes)
        if len(c) >= 2:
            lines["inner" if member_role == "inner" else "outer"].append(LineString(c))
    if not lines["outer"]:
        report.drop(
            role, eid, "has no member ways" if not missing else f"its {missing} member ways are not in the file"
        )
        return None
    if missing:
        report.repair(role, eid, f"{missing} member ways are not in the file")
    polys = [p for c in _rings(lines["outer"], tol) for p in polygon_parts(shapely.make_valid(Polygon(c)))]
    holes = [p for c in _rings(lines["inner"], tol) for p in polygon_parts(shapely.make_valid(Polygon(c)))]
    geom = shapely.unary_union(polys) if polys else Polygon()
    if holes:
        geom = geom.difference(shapely.unary_union(holes))
    geom = as_multipolygon(geom)
    if geom.is_empty or geom.area <= 0:
        report.drop(role, eid, "its member ways enclose no area")
        return None
    return geom


def one_polygon(geom: BaseGeometry, role: str, eid: str, report: Report) -> Polygon | None:
    """The single polygon a parking space must be: slivers of a repair dropped, a space of disjoint parts refused."""
    parts = sorted(polygon_parts(geom), key=lambda p: -p.area)
    if not parts:
        report.drop(role, eid, "encloses no area")
        return None
    total = sum(p.area for p in parts)
    if len(parts) > 1 and sum(p.area for p in parts[1:]) > _SLIVER * total:
        report.drop(role, eid, f"{len(parts)} disjoint parts, not one space")
        return None
    if len(parts) > 1:
        report.repair(role, eid, f"{len(parts) - 1} slivers removed")
    return parts[0]


def width_rectangle(axis: LineString, width: float) -> Polygon | None:
    """Autoware's parking space: the rectangle of ``width`` (the axis' units) centred on the axis from its first
    to its last point (``lanelet::utils::lineStringWithWidthToPolygon``). None when the axis has no length."""
    c = shapely.get_coordinates(axis)
    d = c[-1] - c[0]
    length = float(np.hypot(*d))
    if length <= 0:
        return None
    n = np.array([-d[1], d[0]]) / length * (width / 2)
    return Polygon([c[0] + n, c[-1] + n, c[-1] - n, c[0] - n])


def _bounds(rel: Relation, ways: dict[str, Way], xy: np.ndarray, report: Report, role: str) -> dict | None:
    sides = {}
    for kind, ref, member_role in rel.members:
        if kind == "way" and ref in ways and member_role in ("left", "right"):
            c = _points(xy, ways[ref].nodes)
            if len(c) >= 2:
                sides[member_role] = LineString(c)
    if len(sides) < 2:
        report.drop(role, "r" + rel.id, "its left or right bound is not in the file or has fewer than two nodes")
        return None
    return sides


def lanelet_area(rel: Relation, ways: dict[str, Way], xy: np.ndarray, report: Report, role: str) -> BaseGeometry | None:
    """The area between a lanelet's bounds (a lanelet tagged as a parking space or a floor)."""
    sides = _bounds(rel, ways, xy, report, role)
    if sides is None:
        return None
    ring = np.vstack([shapely.get_coordinates(sides["left"]), shapely.get_coordinates(sides["right"])[::-1]])
    return _polygon(np.vstack([ring, ring[:1]]), role, "r" + rel.id, report)


def lanelet_centreline(rel: Relation, ways: dict[str, Way], xy: np.ndarray, report: Report) -> LineString | None:
    """The centreline of a lanelet: the mean of its left and right bounds, sampled at 16 points."""
    sides = _bounds(rel, ways, xy, report, "lane")
    if sides is None:
        return None
    t = np.linspace(0, 1, 16)
    pl = shapely.get_coordinates(shapely.line_interpolate_point(sides["left"], t, normalized=True))
    pr = shapely.get_coordinates(shapely.line_interpolate_point(sides["right"], t, normalized=True))
    return LineString((pl + pr) / 2)

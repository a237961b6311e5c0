"""A site or town map cropped to its car park: a box the user gives, or the parking area with the most spaces.

Autoware and Lanelet2 maps are often a whole site or town with a parking lot inside; the floor plan is built from
what lies in the crop. Walls, lanes and floor areas are clipped to it; a parking space is kept whole where its
centre is inside. Everything is in the map's planar frame (:func:`parkingtwin.osm.units.planar_coordinates`).
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.geometry.base import BaseGeometry

from ..errors import MapError
from ..params import MapParams
from ..shapes import as_multipolygon
from .report import Report
from .units import geodetic_to_enu

__all__ = ["crop_region", "crop_plan"]


def _box(src: str, bbox: tuple[float, float, float, float], units: str, origin: tuple | None) -> Polygon:
    """``bbox`` (x0, y0, x1, y1) in the map's coordinates (lon/lat degrees for a geodetic map) as a polygon in its
    planar frame."""
    x0, y0, x1, y1 = bbox
    corners = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.float64)
    if units == "geodetic":
        if abs(y0) > 90 or abs(y1) > 90 or abs(x0) > 180 or abs(x1) > 180:
            raise MapError("--bbox", f"{list(bbox)} is not lon/lat degrees (west, south, east, north)",
                           f"{src} is a geodetic map: give its box in lon/lat degrees")
        corners = geodetic_to_enu(corners, origin)
    return Polygon(corners)


def _parking_area(src: str, spaces: list[BaseGeometry], margin: float, report: Report) -> Polygon:
    """The oriented box around the group of spaces (each within ``margin`` of the next, planar units) that holds
    the most of them; the other groups are noted."""
    if not spaces:
        raise MapError("--around-parking", f"{src} has no parking spaces to crop around", "crop with --bbox")
    groups = [g for g in shapely.get_parts(shapely.unary_union([s.buffer(margin) for s in spaces]))]
    centres = shapely.points(shapely.get_coordinates(shapely.centroid(np.asarray(spaces, dtype=object))))
    counts = [int(shapely.contains(g, centres).sum()) for g in groups]
    best = int(np.argmax(counts))
    if len(groups) > 1:
        report.note(f"cropped to the parking area with {counts[best]} spaces; {len(groups) - 1} other area(s) with "
                    f"{sum(counts) - counts[best]} spaces left out (--bbox chooses another)")
    return shapely.minimum_rotated_rectangle(groups[best])


def crop_region(src: str, params: MapParams, units: str, origin: tuple | None, scale: float,
                spaces: list[BaseGeometry], report: Report) -> Polygon | None:
    """The crop the parameters ask for, in the map's planar frame; None for none. ``scale``: metres per planar
    unit; ``spaces``: the parking spaces' polygons in that frame."""
    if params.bbox is not None:
        return _box(src, params.bbox, units, origin)
    if params.around_parking_m is not None:
        return _parking_area(src, spaces, max(params.around_parking_m / scale, 1e-9), report)
    return None


def _clip(geom: BaseGeometry, region: Polygon) -> list[BaseGeometry]:
    """The parts of ``geom`` inside ``region``, one geometry per part of a line (a lane cut twice is two lanes)."""
    cut = geom.intersection(region)
    if geom.geom_type.endswith("Polygon"):
        cut = as_multipolygon(cut)
        return [cut] if cut.area > 0 else []
    lines = [p for p in shapely.get_parts(cut) if p.geom_type == "LineString" and p.length > 0]
    return lines


def crop_plan(src: str, region: Polygon, by_role: dict, space_polys: list, report: Report) -> tuple[dict, list]:
    """``by_role`` (role -> [(element, geometry)]) clipped to ``region`` and ``space_polys`` ([(element,
    polygon)]) kept where their centres are inside it; refused where nothing structural is left."""
    kept = [(e, p) for e, p in space_polys if region.contains(p.centroid)]
    out = {role: [(e, part) for e, g in items for part in _clip(g, region)] for role, items in by_role.items()
           if role != "parking_space"}
    inside = {id(e) for e, _ in kept}
    out["parking_space"] = [(e, g) for e, g in by_role["parking_space"] if id(e) in inside]
    if not kept and not any(out[r] for r in ("boundary", "wall", "column")):
        raise MapError(src, "the crop holds no walls, boundary or parking spaces",
                       "widen --bbox (the map's coordinates; lon/lat for a geodetic map) or --around-parking")
    report.note(f"cropped: {len(kept)} of {len(space_polys)} parking spaces inside")
    return out, kept

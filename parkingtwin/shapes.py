"""Small helpers on shapely geometry shared by the map readers and the geometry."""

from __future__ import annotations

from shapely.geometry import MultiPolygon, Polygon
from shapely.geometry.base import BaseGeometry

__all__ = ["polygon_parts", "as_multipolygon"]


def polygon_parts(geom: BaseGeometry | None) -> list[Polygon]:
    """The non-empty polygons of any geometry (overlays can return collections with lines and points beside them)."""
    if geom is None or geom.is_empty:
        return []
    if isinstance(geom, Polygon):
        return [geom]
    return [p for g in getattr(geom, "geoms", []) for p in polygon_parts(g)]


def as_multipolygon(geom: BaseGeometry | None) -> MultiPolygon:
    """The polygons of any geometry (None: empty) as one MultiPolygon."""
    return MultiPolygon(polygon_parts(geom))

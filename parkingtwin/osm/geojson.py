"""A FloorPlan as GeoJSON: parking spaces (stable ids, the map's own ids and tags) and the solid structure.

Coordinates are world metres (the OSM-aligned floor frame), not WGS84: the collection says so in its ``frame``
member, and carries ``world_from_map`` so that a GIS can bring them back to the map's frame.
"""

from __future__ import annotations

import shapely
import shapely.geometry

from .floorplan import FloorPlan

__all__ = ["plan_geojson"]


def _geom(g, digits: int = 4) -> dict:
    return shapely.geometry.mapping(shapely.set_precision(g, 10 ** -digits))


def plan_geojson(plan: FloorPlan) -> dict:
    """The plan as a GeoJSON FeatureCollection in world metres, ``world_from_map`` beside it."""
    features = [{"type": "Feature", "id": s.id,
                 "properties": {"kind": "parking_space", "id": s.id, "name": s.name, "osm_id": s.id[1:],
                                "osm_type": "way" if s.id[0] == "w" else "relation", "tags": s.tags,
                                "area_m2": round(s.polygon.area, 3)},
                 "geometry": _geom(s.polygon)} for s in plan.spaces]
    features += [
        {
            "type": "Feature",
            "id": f"solid{k}",
            "properties": {"kind": "structure", "area_m2": round(p.area, 3)},
            "geometry": _geom(p),
        }
        for k, p in enumerate(plan.solid.geoms)
    ]
    features += [
        {
            "type": "Feature",
            "id": "floor",
            "properties": {"kind": "floor", "area_m2": round(plan.floor.area, 1)},
            "geometry": _geom(plan.floor),
        }
    ]
    return {"type": "FeatureCollection", "frame": "parkingtwin world: metres, OSM-aligned, z up",
            "source": plan.source, "profile": plan.profile, "level": plan.level,
            "world_from_map": plan.world_from_map.tolist(), "features": features}

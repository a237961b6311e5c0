"""FloorPlan: a map's floor in metres, rotated so its structure is axis-aligned (the world frame of DESIGN.md)."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPolygon, Polygon
from shapely.geometry.base import BaseGeometry

from ..errors import MapError
from ..params import MapParams
from ..shapes import as_multipolygon
from .align import dominant_angle, edge_segments, rotation_2d
from .profiles import TagProfile, detect_profile, get_profile
from .units import geodetic_to_enu, median_short_side
from .xml import RawMap, read_osm_xml

__all__ = ["ParkingSpace", "Marking", "FloorPlan", "read_floorplan", "build_floorplan"]

_CLOSE_TOL = 1e-3  # metres: a way whose ends are this close is closed


@dataclass(frozen=True)
class ParkingSpace:
    """A parking space. ``id`` is stable across reads of the same map: the OSM element it came from."""

    id: str
    name: str
    polygon: Polygon  # world metres
    tags: dict[str, str]


@dataclass(frozen=True)
class Marking:
    kind: str  # the tag value that classified it (e.g. ICPARK sType)
    geometry: BaseGeometry  # world metres
    name: str = ""


@dataclass
class FloorPlan:
    """One floor in the world frame: x, y metres after the dominant-orientation rotation, origin at the site's
    lower-left corner (so tile indices are non-negative).

    ``world_from_map`` is the 4x4 similarity from the map's planar frame to world: raw map units for maps in
    map units, or local east/north/up metres at ``origin_lonlat`` for geodetic maps.
    """

    source: str
    profile: str
    level: str | None
    levels: tuple[str, ...]
    units: str
    metres_per_unit: float | None
    origin_lonlat: tuple[float, float] | None
    theta_deg: float
    world_from_map: np.ndarray
    floor: MultiPolygon
    solid: MultiPolygon
    spaces: list[ParkingSpace]
    lanes: list[LineString]
    markings: list[Marking]
    outer_wall_m: float
    notes: list[str] = field(default_factory=list)

    @cached_property
    def free(self) -> MultiPolygon:
        """The floor no structure stands on."""
        return as_multipolygon(self.floor.difference(self.solid))

    @cached_property
    def site(self) -> Polygon | MultiPolygon:
        """The floor and a solid band of ``outer_wall_m`` around it: the domain the static mesh closes over."""
        return self.floor.buffer(self.outer_wall_m, join_style="mitre", mitre_limit=3.0)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        return tuple(self.site.bounds)

    def to_world(self, xy_map: np.ndarray) -> np.ndarray:
        """(N, 2) map-frame coordinates -> (N, 2) world metres."""
        return xy_map @ self.world_from_map[:2, :2].T + self.world_from_map[:2, 3]

    def to_map(self, xy_world: np.ndarray) -> np.ndarray:
        """(N, 2) world metres -> (N, 2) map-frame coordinates."""
        inv = np.linalg.inv(self.world_from_map)
        return xy_world @ inv[:2, :2].T + inv[:2, 3]

    def pose_to_world(self, T_map_c: np.ndarray) -> np.ndarray:
        """A (4, 4) camera-to-map pose (map frame in metres; z up) -> camera-to-world ``T_wc``."""
        W = self.world_from_map.copy()
        s = np.linalg.norm(W[:3, 0])
        W[:3, :3] /= s  # poses carry metres already; keep the rotation only
        return W @ T_map_c

    def summary(self) -> dict:
        spaces = [s.polygon for s in self.spaces]
        b = self.site.bounds
        return {
            "source": self.source, "profile": self.profile, "level": self.level, "levels": list(self.levels),
            "units": self.units, "metres_per_unit": self.metres_per_unit, "theta_deg": round(self.theta_deg, 4),
            "parking_spaces": len(self.spaces),
            "slot_width_median_m": round(median_short_side(spaces), 4) if spaces else None,
            "floor_area_m2": round(self.floor.area, 1), "free_area_m2": round(self.free.area, 1),
            "extent_m": [round(b[2] - b[0], 2), round(b[3] - b[1], 2)],
            "lanes": len(self.lanes), "markings": len(self.markings),
        }


def _levels(value: str | None) -> list[str]:
    if not value:
        return []
    out = []
    for part in value.replace(",", ";").split(";"):
        part = part.strip()
        if "-" in part[1:]:  # a range "0-2", not a negative level "-1"
            a, b = part[0] + part[1:].split("-", 1)[0], part[1:].split("-", 1)[1]
            try:
                out += [str(x) for x in range(int(float(a)), int(float(b)) + 1)]
                continue
            except ValueError:
                pass
        out.append(part)
    return [_norm_level(x) for x in out]


def _norm_level(x: str) -> str:
    try:
        f = float(x)
        return str(int(f)) if f.is_integer() else str(f)
    except ValueError:
        return x


def _level_key(x: str) -> tuple:
    try:
        return (0, float(x))
    except ValueError:
        return (1, x)


class _Builder:
    """Turns classified raw elements into metric shapely geometry, collecting repairs as warnings."""

    def __init__(self, raw: RawMap, xy: np.ndarray) -> None:
        self.raw, self.xy = raw, xy
        self.invalid: dict[str, list[str]] = {}  # role -> ids of repaired self-intersecting polygons

    def way(self, way, role: str) -> BaseGeometry:
        c = self.xy[way.nodes]
        closed = len(c) >= 4 and np.linalg.norm(c[0] - c[-1]) <= _CLOSE_TOL
        if role in ("boundary", "floor") and not closed and len(c) >= 3:
            gap = float(np.linalg.norm(c[0] - c[-1]))
            warnings.warn(f"{self.raw.source}: way {way.id} should be closed but is open (gap {gap:.2f} m); closed it",
                          stacklevel=3)
            c, closed = np.vstack([c, c[:1]]), True
        if not closed:
            return LineString(c)
        poly = Polygon(c)
        if poly.is_valid:
            return poly
        self.invalid.setdefault(role, []).append(way.id)
        return as_multipolygon(shapely.make_valid(poly))

    def multipolygon(self, rel, ways: dict) -> BaseGeometry:
        lines = {"outer": [], "inner": []}
        for kind, ref, role in rel.members:
            if kind == "way" and ref in ways:
                lines["inner" if role == "inner" else "outer"].append(LineString(self.xy[ways[ref].nodes]))
        outer = shapely.unary_union(list(shapely.polygonize(lines["outer"]).geoms)) if lines["outer"] else Polygon()
        inner = shapely.unary_union(list(shapely.polygonize(lines["inner"]).geoms)) if lines["inner"] else Polygon()
        return as_multipolygon(outer.difference(inner))

    def lanelet(self, rel, ways: dict) -> LineString | None:
        sides = {role: ways[ref] for kind, ref, role in rel.members if kind == "way" and ref in ways}
        if "left" not in sides or "right" not in sides:
            return None
        left, right = LineString(self.xy[sides["left"].nodes]), LineString(self.xy[sides["right"].nodes])
        t = np.linspace(0, 1, 16)
        pl = shapely.get_coordinates(shapely.line_interpolate_point(left, t, normalized=True))
        pr = shapely.get_coordinates(shapely.line_interpolate_point(right, t, normalized=True))
        return LineString((pl + pr) / 2)


def read_floorplan(path: str | Path, params: MapParams = MapParams()) -> FloorPlan:
    """Read an OSM XML map into a :class:`FloorPlan` (see :func:`build_floorplan`)."""
    return build_floorplan(read_osm_xml(path), params)


def build_floorplan(raw: RawMap, params: MapParams = MapParams()) -> FloorPlan:
    """Classify a raw map through its tag profile, bring it to metres, pick a level and align it.

    Raises:
        MapError: unknown profile or level, no floor, a map in map units without parking spaces to scale it.
    """
    src = raw.source
    profile: TagProfile = detect_profile(raw) if params.profile == "auto" else get_profile(params.profile)

    elements = [("way", w, profile.role(w.tags)) for w in raw.ways] + [("rel", r, profile.role(r.tags)) for r in raw.relations]
    elements = [e for e in elements if e[2] not in (None, "ignore")]
    levels = sorted({lv for _, e, role in elements if role != "marking" for lv in _levels(e.tags.get(profile.level_key))},
                    key=_level_key)
    level = _norm_level(params.level) if params.level is not None else None
    if level is not None and levels and level not in levels:
        raise MapError(src, f"level {params.level!r} is not in the map", f"its levels: {', '.join(levels)}")
    if level is None and len(levels) > 1:
        level = levels[0]
        warnings.warn(f"{src}: the map has levels {', '.join(levels)}; using level {level} (pass --level to choose)",
                      stacklevel=2)
    elif level is None and levels:
        level = levels[0]
    if level is not None:
        elements = [e for e in elements if not e[1].tags.get(profile.level_key) or level in _levels(e[1].tags.get(profile.level_key))]

    units = profile.units if params.units == "auto" else params.units
    used = np.unique(np.concatenate([w.nodes for kind, w, _ in elements if kind == "way"] or [np.arange(len(raw.lonlat))]))
    ll = raw.lonlat
    origin_lonlat, mpu = None, None
    if units == "geodetic":
        lo, hi = ll[used].min(0), ll[used].max(0)
        if lo[1] < -90 or hi[1] > 90 or lo[0] < -180 or hi[0] > 180:
            raise MapError(src, "coordinates are outside lat/lon range", "pass --units map for a map in drawing units")
        origin_lonlat = (float((lo[0] + hi[0]) / 2), float((lo[1] + hi[1]) / 2))
        xy = np.zeros_like(ll)
        xy[used] = geodetic_to_enu(ll[used], origin_lonlat)
        scale = 1.0
    elif units == "map":
        xy, scale = ll, 1.0
    else:
        raise MapError("--units", f"unknown units {units!r}", "use auto, geodetic or map")

    b = _Builder(raw, xy)
    ways = raw.way_by_id()
    by_role: dict[str, list[tuple[object, BaseGeometry]]] = {r: [] for r in ("boundary", "floor", "wall", "column", "parking_space", "lane", "marking")}
    member_ways = {ref for kind, rel, role in elements if kind == "rel" for _, ref, _ in rel.members}
    for kind, e, role in elements:
        if kind == "way":
            if role == "lane" and e.id in member_ways:
                continue
            geom = b.way(e, role)
        elif e.tags.get("type") == "multipolygon":
            geom = b.multipolygon(e, ways)
            # a Lanelet2 parking relation repeats its outer way, which is itself tagged
            if role == "parking_space" and any(ways.get(ref) is not None and profile.role(ways[ref].tags) == role
                                               for _, ref, _ in e.members):
                continue
        elif role == "lane":
            geom = b.lanelet(e, ways)
        else:
            continue
        if geom is not None and not geom.is_empty:
            by_role[role].append((e, geom))
    if b.invalid:
        counts = ", ".join(f"{len(v)} {role}" for role, v in sorted(b.invalid.items()))
        first = [i for v in b.invalid.values() for i in v][:5]
        warnings.warn(f"{src}: self-intersecting polygons repaired ({counts}; ways {', '.join(first)}, ...)", stacklevel=2)

    space_polys = [(e, g) for e, g in by_role["parking_space"] if g.geom_type.endswith("Polygon")]
    structural = [g for r in ("boundary", "wall", "column", "parking_space") for _, g in by_role[r]]
    if not structural:
        raise MapError(src, f"profile {profile.name!r} finds no walls, boundary or parking spaces on this level")
    if units == "map":
        if params.metres_per_unit:
            scale = float(params.metres_per_unit)
        elif space_polys:
            scale = params.slot_width_m / median_short_side([g for _, g in space_polys])
        else:
            raise MapError(src, "the map is in map units and has no parking spaces to scale it from",
                           "pass --metres-per-unit")
        mpu = scale

    # the smallest rotation that aligns the structure: theta in [-45, 45)
    theta = (dominant_angle(edge_segments(structural)) + 45.0) % 90.0 - 45.0
    R = rotation_2d(-theta) * scale

    def tf(geom: BaseGeometry, t: np.ndarray = np.zeros(2)) -> BaseGeometry:
        return shapely.transform(geom, lambda c: c @ R.T + t)

    # floor: the boundary if the map has one, else the floor areas, else the envelope of everything
    notes = []
    if by_role["boundary"]:
        floor = shapely.unary_union([g for _, g in by_role["boundary"] if g.geom_type.endswith("Polygon")])
    elif by_role["floor"]:
        floor = shapely.unary_union([g for _, g in by_role["floor"] if g.geom_type.endswith("Polygon")])
    else:
        floor = shapely.unary_union(structural).envelope
        notes.append("no boundary or floor areas in the map: the floor is the envelope of its structure")
        warnings.warn(f"{src}: {notes[-1]}", stacklevel=2)
    floor = tf(floor)
    if floor.is_empty or floor.area <= 0:
        raise MapError(src, "the floor boundary encloses no area")

    line_r = params.wall_thickness_m / 2
    solids = []
    for role in ("wall", "column"):
        for _, g in by_role[role]:
            g = tf(g)
            solids.append(g if g.geom_type.endswith("Polygon") else g.buffer(line_r, cap_style="flat", join_style="mitre"))
    solid = shapely.unary_union(solids) if solids else MultiPolygon()

    site0 = floor.buffer(params.outer_wall_thickness_m, join_style="mitre", mitre_limit=3.0)
    t = -np.array(site0.bounds[:2])
    floor, solid = shapely.affinity.translate(floor, *t), shapely.affinity.translate(solid, *t)
    solid = as_multipolygon(solid.intersection(floor))
    W = np.eye(4)
    W[:2, :2], W[:2, 3] = R, t
    if units == "map":
        W[2, 2] = 1.0  # heights are metres already

    def name(tags: dict) -> str:
        return tags.get("name") or tags.get("ref") or ""

    spaces = [ParkingSpace(("w" if hasattr(e, "nodes") else "r") + e.id, name(e.tags), tf(g, t), dict(e.tags))
              for e, g in space_polys]
    lanes = [tf(g, t) for _, g in by_role["lane"] if g.geom_type == "LineString"]
    markings = [Marking(e.tags.get("sType", ""), tf(g, t), name(e.tags)) for e, g in by_role["marking"] + [
        (e, g) for e, g in by_role["lane"] if g.geom_type != "LineString"]]
    return FloorPlan(src, profile.name, level, tuple(levels), units, mpu, origin_lonlat, theta, W,
                     as_multipolygon(floor), solid, spaces, lanes, markings, params.outer_wall_thickness_m, notes)

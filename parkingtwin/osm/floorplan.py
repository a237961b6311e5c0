"""FloorPlan: a map's floor in metres, rotated so its structure is axis-aligned (the world frame of DESIGN.md)."""

from __future__ import annotations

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
from .classify import Element, classify, report_broken, report_unread, select_level
from .crop import crop_plan, crop_region
from .elements import (
    area_geometry,
    is_area_relation,
    lanelet_area,
    lanelet_centreline,
    one_polygon,
    parse_width,
    way_geometry,
    width_rectangle,
)
from .profiles import ROLES, TagProfile, detect_profile, get_profile
from .report import Report
from .units import median_short_side, planar_coordinates
from .xml import RawMap, read_osm_xml

__all__ = ["FloorPlan", "Marking", "ParkingSpace", "build_floorplan", "read_floorplan"]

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
    map units, the nodes' ``local_x``/``local_y`` metres for ``local`` maps, or local east/north/up metres at
    ``origin_lonlat`` for geodetic maps.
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
    profile_reason: str = ""
    report: dict = field(default_factory=dict)  # Report.as_dict(): dropped, dropped_why, repaired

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
            "profile_reason": self.profile_reason, **self.report,
        }


def read_floorplan(path: str | Path, params: MapParams | None = None) -> FloorPlan:
    """Read an OSM XML map into a :class:`FloorPlan` (see :func:`build_floorplan`)."""
    return build_floorplan(read_osm_xml(path), params)


def _farthest(by_role: dict, scale: float) -> str:
    """Which element reaches farthest from the median of all elements' centres, and how far (for an error)."""
    items = [(e, g) for role in ("boundary", "floor", "wall", "column", "parking_space") for e, g in by_role[role]]
    if not items:
        return ""
    c = shapely.get_coordinates(shapely.centroid(np.asarray([g for _, g in items], dtype=object)))
    mid = np.median(c, axis=0)
    reach = [float(shapely.hausdorff_distance(g, shapely.Point(mid))) for _, g in items]
    k = int(np.argmax(reach))
    item = items[k][0]
    return f": {item.eid} ({item.role.replace('_', ' ')}) reaches {reach[k] * scale / 1e3:.3g} km from the rest"


def _ring_closed(way, xy: np.ndarray, tol: float) -> bool:
    """Closed by its coordinates (some writers end a ring on a second node at the first one's place)."""
    n = way.nodes
    return len(n) >= 4 and bool(np.linalg.norm(xy[n[0]] - xy[n[-1]]) <= tol)


def _said(report: Report) -> str:
    text = report.message()
    return f" ({text})" if text else ""


def _profile(raw: RawMap, params: MapParams) -> tuple[TagProfile, str]:
    if params.profile == "auto":
        return detect_profile(raw)
    return get_profile(params.profile), f"--profile {params.profile}"


def _geometries(raw: RawMap, elements: list[Element], xy: np.ndarray, tol: tuple[float, str], profile: TagProfile,
                report: Report) -> dict[str, list[tuple[Element, BaseGeometry]]]:
    """Each element's geometry in the map frame, by role. An area relation stands for the member ways that
    carry its own role (Lanelet2 tags both), unless it only repeats one closed way: then the way stands.
    ``tol``: (distance within which a way's ends are one point, its unit's name)."""
    ways = raw.way_by_id()
    by_role: dict[str, list] = {r: [] for r in ROLES if r != "ignore"}
    consumed: set[str] = set()
    member_ways = {ref for e in elements if e.kind == "rel" for kind, ref, _ in e.obj.members if kind == "way"}
    for e in elements:
        if e.kind != "rel":
            continue
        rel = e.obj
        if e.role == "lane" and not is_area_relation(rel):
            geom = lanelet_centreline(rel, ways, xy, report)
        elif rel.tags.get("type") == "lanelet" and e.role in ("parking_space", "floor"):
            geom = lanelet_area(rel, ways, xy, report, e.role)
        elif is_area_relation(rel):
            same = [ref for kind, ref, _ in rel.members if kind == "way" and ref in ways
                    and profile.role(ways[ref].tags) == e.role]
            if len(rel.members) == 1 and same and _ring_closed(ways[same[0]], xy, tol[0]):
                continue
            consumed.update(same)
            geom = area_geometry(rel, ways, e.role, xy, tol[0], report)
        else:
            report.drop(e.role, e.eid, f"a relation of type {rel.tags.get('type', '(none)')!r}, not an area")
            continue
        if geom is not None:
            by_role[e.role].append((e, geom))
    for e in elements:
        if e.kind != "way" or e.obj.id in consumed or (e.role == "lane" and e.obj.id in member_ways):
            continue
        geom = way_geometry(e.obj, e.role, xy, tol, profile.implicit_close, report)
        if geom is not None:
            by_role[e.role].append((e, geom))
    return by_role


def _outlines(by_role: dict, report: Report) -> dict[int, Polygon]:
    """The parking spaces drawn as outlines, each as one polygon in the map frame: index into
    ``by_role["parking_space"]`` -> polygon (axis lines with a width are :func:`_space_polygons`' to make)."""
    out = {}
    for k, (e, geom) in enumerate(by_role["parking_space"]):
        if geom.geom_type != "LineString":
            poly = one_polygon(geom, "parking_space", e.eid, report)
            if poly is not None:
                out[k] = poly
    return out


def _space_polygons(by_role: dict, outlines: dict[int, Polygon], scale: float,
                    report: Report) -> list[tuple[Element, Polygon]]:
    """Every parking space as one polygon in the map frame, in the map's order: the outlines, and the axis lines
    with a width (metres) as rectangles, which in map units needs ``scale`` (metres per unit)."""
    out = []
    for k, (e, geom) in enumerate(by_role["parking_space"]):
        if k in outlines:
            out.append((e, outlines[k]))
        elif geom.geom_type == "LineString":
            rect = width_rectangle(geom, parse_width(e.obj.tags) / scale)
            if rect is None:
                report.drop("parking_space", e.eid, "its axis has no length")
            else:
                out.append((e, rect))
    return out


def _scale(src: str, units: str, outlines: dict[int, Polygon], any_spaces: bool,
           params: MapParams) -> tuple[float, float | None]:
    """(metres per planar unit, the map-unit scale or None): map units are scaled from the outlined spaces."""
    if units != "map":
        return 1.0, None
    if params.metres_per_unit:
        return float(params.metres_per_unit), float(params.metres_per_unit)
    if not outlines:
        hint = ("its spaces are lines with a width in metres: pass --metres-per-unit" if any_spaces
                else "pass --metres-per-unit")
        raise MapError(src, "the map is in map units and has no parking-space outlines to scale it from", hint)
    s = params.slot_width_m / median_short_side(list(outlines.values()))
    return s, s


def _floor(by_role: dict, structure: list[BaseGeometry], lanes: list[BaseGeometry],
           tf, reach_m: float, report: Report) -> BaseGeometry:
    """The boundary if the map has one, else the union of its floor areas, else the aligned box around its
    structure and spaces (taken after the rotation, so that it is square to the plan), widened by its lanes only
    as far as ``reach_m`` beyond it: a lanelet that leaves the garage for the street does not bring the street."""
    for role in ("boundary", "floor"):
        areas = [g for _, g in by_role[role] if g.geom_type.endswith("Polygon")]
        if areas:
            return tf(shapely.unary_union(areas))
    report.note("no boundary or floor areas on this level: the floor is the aligned box around its structure")
    box = tf(shapely.unary_union(structure)).envelope
    near = tf(shapely.unary_union(lanes)).intersection(box.buffer(reach_m, join_style="mitre")) if lanes else box
    return shapely.unary_union([box, near]).envelope


def _check_extent(src: str, floor: BaseGeometry, units: str, by_role: dict, scale: float, params: MapParams) -> None:
    """A floor under 2 m or over ``max_extent_m`` across is a unit mix-up or a stray node, not a car park."""
    b = floor.bounds
    if max(b[2] - b[0], b[3] - b[1]) < 2.0:
        raise MapError(src, f"the floor spans only {b[2] - b[0]:.3g} m x {b[3] - b[1]:.3g} m",
                       "the wrong --metres-per-unit or --units?" if units == "map" else "the wrong --units?")
    if max(b[2] - b[0], b[3] - b[1]) > params.max_extent_m:
        raise MapError(src, f"the floor spans {(b[2] - b[0]) / 1e3:.3g} km x {(b[3] - b[1]) / 1e3:.3g} km, more than "
                       f"max_extent_m ({params.max_extent_m:g} m){_farthest(by_role, scale)}",
                       "move or delete that node, or pass the right --units / --metres-per-unit; for a site or "
                       "town map, crop it to its car park with --around-parking [MARGIN_M] or --bbox X0,Y0,X1,Y1")


def _placed(floor: BaseGeometry, structure: list[BaseGeometry],
            params: MapParams) -> tuple[BaseGeometry, MultiPolygon, np.ndarray]:
    """(floor, solid, shift): line walls buffered to ``wall_thickness_m``, and everything shifted so that the
    site's lower-left corner (the floor and its outer wall band) is the origin. Metres, aligned."""
    line_r = params.wall_thickness_m / 2
    solids = [g if g.geom_type.endswith("Polygon") else g.buffer(line_r, cap_style="flat", join_style="mitre")
              for g in structure]
    solid = shapely.unary_union(solids) if solids else MultiPolygon()
    site0 = floor.buffer(params.outer_wall_thickness_m, join_style="mitre", mitre_limit=3.0)
    t = -np.array(site0.bounds[:2])
    floor, solid = shapely.affinity.translate(floor, *t), shapely.affinity.translate(solid, *t)
    return floor, as_multipolygon(solid.intersection(floor)), t


def _placed_features(by_role: dict, space_polys: list, tf, t: np.ndarray) -> tuple[list, list, list]:
    """Parking spaces, lanes and markings in world metres (``tf`` with the placement shift ``t``)."""
    def name(tags: dict) -> str:
        return tags.get("name") or tags.get("ref") or ""

    spaces = [ParkingSpace(e.eid, name(e.obj.tags), tf(g, t), dict(e.obj.tags)) for e, g in space_polys]
    lanes = [tf(g, t) for _, g in by_role["lane"] if g.geom_type == "LineString"]
    drawn = by_role["marking"] + [(e, g) for e, g in by_role["lane"] if g.geom_type != "LineString"]
    markings = [Marking(e.obj.tags.get("sType", ""), tf(g, t), name(e.obj.tags)) for e, g in drawn]
    return spaces, lanes, markings


def build_floorplan(raw: RawMap, params: MapParams | None = None) -> FloorPlan:
    """Classify a raw map through its tag profile, bring it to metres, pick a level and align it.

    Elements that cannot be used, and repairs, are said once as a warning and kept in ``plan.report``.

    Raises:
        MapError: unknown profile or level, no floor, a map in map units without parking spaces to scale it.
    """
    params = params or MapParams()
    src = raw.source
    profile, why = _profile(raw, params)
    report = Report()
    elements, levels, level = select_level(src, classify(raw, profile), profile, params.level)
    report_broken(raw, profile, level, report)
    report_unread(raw, profile, elements, level, report)
    structural_roles = ("boundary", "wall", "column", "parking_space")

    def nothing_structural() -> MapError:
        return MapError(src, f"profile {profile.name!r} ({why}) finds no usable walls, boundary or parking spaces"
                        + (f" on level {level}" if level is not None else "") + _said(report),
                        "pass --profile to pick another tag scheme, or --level another level")

    if not any(e.role in structural_roles for e in elements):
        raise nothing_structural()
    units = "auto:" + profile.units if params.units == "auto" else params.units
    units, xy, origin_lonlat, tol = planar_coordinates(raw, elements, units)
    by_role = _geometries(raw, elements, xy, (tol, "map units" if units == "map" else "m"), profile, report)
    if not any(by_role[r] for r in structural_roles):
        raise nothing_structural()
    outlines = _outlines(by_role, report)
    scale, mpu = _scale(src, units, outlines, bool(by_role["parking_space"]), params)
    space_polys = _space_polygons(by_role, outlines, scale, report)
    region = crop_region(src, params, units, origin_lonlat, scale, [g for _, g in space_polys], report)
    if region is not None:
        by_role, space_polys = crop_plan(src, region, by_role, space_polys, report)
    structural = [g for r in ("boundary", "wall", "column") for _, g in by_role[r]] + [g for _, g in space_polys]
    if not space_polys:
        report.note(f"level {level} has no parking spaces" if level is not None else "the map has no parking spaces")

    # the smallest rotation that aligns the structure: theta in [-45, 45)
    theta = (dominant_angle(edge_segments(structural)) + 45.0) % 90.0 - 45.0
    R = rotation_2d(-theta) * scale

    def tf(geom: BaseGeometry, t: np.ndarray | None = None) -> BaseGeometry:
        shift = np.zeros(2) if t is None else t
        return shapely.transform(geom, lambda c: c @ R.T + shift)

    floor = _floor(by_role, structural, [g for _, g in by_role["lane"]], tf, params.lane_reach_m, report)
    if floor.is_empty or floor.area <= 0:
        raise MapError(src, "the floor boundary encloses no area")
    _check_extent(src, floor, units, by_role, scale, params)
    floor, solid, t = _placed(floor, [tf(g) for role in ("wall", "column") for _, g in by_role[role]], params)
    W = np.eye(4)
    W[:2, :2], W[:2, 3] = R, t
    spaces, lanes, markings = _placed_features(by_role, space_polys, tf, t)
    report.warn(src)
    return FloorPlan(src, profile.name, level, levels, units, mpu, origin_lonlat, theta, W, as_multipolygon(floor),
                     solid, spaces, lanes, markings, params.outer_wall_thickness_m, list(report.notes), why,
                     report.as_dict())

"""A generated parking lot: driving aisles, rows of 2.5 m x 5.3 m spaces, a column grid of about 8 m, a lift core.

It is written as a standard-OSM map in real lat/lon (so the readers are exercised end to end) and read back.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..osm.units import enu_to_geodetic
from ..osm.write import write_osm_xml

__all__ = ["LotSpec", "write_lot_osm"]


@dataclass(frozen=True)
class LotSpec:
    aisles: int = 2  # driving aisles along x, each between two rows of spaces
    spaces_per_row: int = 12
    space_w: float = 2.5
    space_d: float = 5.3
    aisle_w: float = 6.5
    end_aisle_w: float = 7.0  # the turning aisle at both ends
    column_every: int = 3  # a column between every 3 spaces (7.5 m)
    column_size: float = 0.6
    lat0: float = 48.137
    lon0: float = 11.575


def _layout(spec: LotSpec) -> tuple[list, list, list, list, list, tuple[float, float]]:
    """Boundary, columns, spaces (with refs), walls (rectangles), lane lines in local metres."""
    row_len = spec.spaces_per_row * spec.space_w
    W = row_len + 2 * spec.end_aisle_w
    unit = 2 * spec.space_d + spec.aisle_w
    H = spec.aisles * unit
    spaces, columns, lanes = [], [], []
    n = 1
    for a in range(spec.aisles):
        y0 = a * unit
        rows = [(y0, "down"), (y0 + spec.space_d + spec.aisle_w, "up")]
        lanes.append([(spec.end_aisle_w / 2, y0 + spec.space_d + spec.aisle_w / 2),
                      (W - spec.end_aisle_w / 2, y0 + spec.space_d + spec.aisle_w / 2)])
        for ry, _ in rows:
            for k in range(spec.spaces_per_row):
                x = spec.end_aisle_w + k * spec.space_w
                spaces.append(
                    (
                        [
                            (x, ry),
                            (x + spec.space_w, ry),
                            (x + spec.space_w, ry + spec.space_d),
                            (x, ry + spec.space_d),
                        ],
                        f"{n:03d}",
                    )
                )
                n += 1
        # columns on the back line between this aisle's upper row and the next aisle's lower row
        if a < spec.aisles - 1:
            yb = y0 + unit
            for k in range(0, spec.spaces_per_row + 1, spec.column_every):
                x = spec.end_aisle_w + k * spec.space_w
                c = spec.column_size / 2
                columns.append([(x - c, yb - c), (x + c, yb - c), (x + c, yb + c), (x - c, yb + c)])
    # a lift core in the far end aisle, against the wall
    core = [(W - 3.0, H / 2 - 2.0), (W, H / 2 - 2.0), (W, H / 2 + 2.0), (W - 3.0, H / 2 + 2.0)]
    boundary = [(0, 0), (W, 0), (W, H), (0, H)]
    return boundary, columns, spaces, [core], lanes, (W, H)


def write_lot_osm(spec: LotSpec, path: str | Path) -> Path:
    """Write the lot as OSM XML (standard tags) and return the path."""
    boundary, columns, spaces, walls, lanes, _ = _layout(spec)
    nodes, ways = [], []

    def way(points, tags, closed=True):
        ids = []
        lonlat = enu_to_geodetic(np.asarray(points, float), (spec.lon0, spec.lat0))  # exact metres on the ellipsoid
        for lon, lat in lonlat:
            nodes.append((len(nodes) + 1, lon, lat))
            ids.append(len(nodes))
        ways.append((len(ways) + 1, ids + ids[:1] if closed else ids, tags))

    way(boundary, {"amenity": "parking", "parking": "underground", "level": "-1", "name": "generated lot"})
    for c in columns:
        way(c, {"indoor": "column", "level": "-1"})
    for w in walls:
        way(w, {"indoor": "wall", "level": "-1", "name": "lift core"})
    for poly, ref in spaces:
        way(poly, {"amenity": "parking_space", "ref": ref, "level": "-1"})
    for line in lanes:
        way(line, {"highway": "service", "service": "parking_aisle", "oneway": "yes", "level": "-1"}, closed=False)
    return write_osm_xml(path, {i: (float(lon), float(lat)) for i, lon, lat in nodes}, ways, "parkingtwin sim")

"""The map drawn onto the floor: a texture of what the map knows (space outlines, markings) before any frame is
fused."""

from __future__ import annotations

import cv2
import numpy as np
import shapely

__all__ = ["FLOOR_RGB", "PALETTE", "SYMBOL_MAX_M2", "plan_texture"]

FLOOR_RGB = (132, 132, 128)
# closed markings up to this area are painted symbols (wheel stops, icons, arrows): filled; larger ones (the outline
# of a row of spaces) are lines. The sim paints them the same way (parkingtwin/sim/materials.py).
SYMBOL_MAX_M2 = 4.0
_LINE_RGB = (232, 232, 224)
_MARK_RGB = (214, 190, 70)
PALETTE = np.array([FLOOR_RGB, _LINE_RGB, _MARK_RGB], np.uint8)  # the drawing's colours (anti-aliased between)


def _polylines(geoms: list, origin: tuple[float, float], texel: float, n: int) -> list[np.ndarray]:
    out = []
    for g in geoms:
        rings = shapely.get_rings(g) if g.geom_type.endswith("Polygon") else [g]
        for r in np.atleast_1d(rings):
            c = shapely.get_coordinates(r)
            if len(c) >= 2:
                px = (c - origin) / texel - 0.5
                px[:, 1] = n - 1 - px[:, 1]  # image rows run down, y runs up
                out.append(np.round(px * 16).astype(np.int32))
    return out


def plan_texture(spaces: list, marks: list, bounds: tuple[float, float, float, float], texel_m: float,
                 line_width_m: float = 0.12) -> np.ndarray:
    """(N, N, 3) uint8 sRGB floor texture of a tile; row 0 is the tile's top edge (max y), column 0 its left edge.

    Args:
        spaces: parking-space polygons (outlined in white); marks: lane lines and markings (yellow); world metres.
    """
    n = int(round((bounds[2] - bounds[0]) / texel_m))
    img = np.empty((n, n, 3), np.uint8)
    img[:] = FLOOR_RGB
    window = shapely.box(*bounds).buffer(line_width_m)
    spaces = [g for g in spaces if g.intersects(window)]
    marks = [g for g in marks if g.intersects(window)]
    width = max(1, int(round(line_width_m / texel_m)))
    symbols = [g for g in marks if g.geom_type.endswith("Polygon") and g.area <= SYMBOL_MAX_M2]
    lines = [g for g in marks if not (g.geom_type.endswith("Polygon") and g.area <= SYMBOL_MAX_M2)]
    if symbols:
        cv2.fillPoly(img, _polylines(symbols, bounds[:2], texel_m, n), _MARK_RGB, cv2.LINE_AA, 4)
    cv2.polylines(img, _polylines(lines, bounds[:2], texel_m, n), False, _MARK_RGB, width, cv2.LINE_AA, 4)
    cv2.polylines(img, _polylines(spaces, bounds[:2], texel_m, n), True, _LINE_RGB, width, cv2.LINE_AA, 4)
    return img

"""Vehicle residue on the floor: how much of the floor where cars stood shows a car rather than the floor.

The residue is counted on the twin's floor texels, not on rendered pixels: a texel inside a footprint is residue when
more than half of its fused colour weight came from pixels the GT marks as vehicle. Colour differences cannot tell a
grey car from a grey floor; the weights can.
"""

from __future__ import annotations

import numpy as np
import shapely

__all__ = ["vehicle_footprints", "texel_residue"]


def vehicle_footprints(scene: dict, inset_m: float = 0.2) -> shapely.MultiPolygon | None:
    """Where vehicles stood in the sim's ``gt/scene.json`` (parked ones and those that left or arrived), each footprint
    shrunk by ``inset_m`` (inside the body, away from its outline); None when none did."""
    polys = []
    for v in scene["vehicles"]:
        if v["kind"] == "driving" or v["start"] is None:
            continue
        x, y, yaw = v["start"]
        c, s = np.cos(yaw), np.sin(yaw)
        hl, hw = v["length"] / 2 - inset_m, v["width"] / 2 - inset_m
        corners = [(x + c * a - s * b, y + s * a + c * b) for a, b in ((-hl, -hw), (hl, -hw), (hl, hw), (-hl, hw))]
        polys.append(shapely.Polygon(corners))
    return shapely.MultiPolygon(polys) if polys else None


def texel_residue(
    weight: np.ndarray, vehicle_weight: np.ndarray, inside: np.ndarray, share: float = 0.5
) -> tuple[int, int]:
    """(residue texels, observed texels) among the texels ``inside`` the footprints.

    Args:
        weight: (K,) the texels' total fused weight. vehicle_weight: (K,) the part of it from GT vehicle pixels.
        inside: (K,) bool, the texel's centre lies in a footprint.
    """
    seen = inside & (weight > 0)
    return int((seen & (vehicle_weight > share * weight)).sum()), int(seen.sum())

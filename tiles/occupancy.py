"""A store's parking-space occupancy as GeoJSON in the map's coordinates (WGS84 lon/lat for geodetic maps)."""

from __future__ import annotations

import math

import numpy as np

from parkingtwin.occupancy import UNKNOWN, SpaceState
from parkingtwin.osm.units import enu_to_geodetic

from .store import TileStore

__all__ = ["occupancy_geojson"]


def _to_map(store: TileStore, xy: np.ndarray) -> np.ndarray:
    inv = np.linalg.inv(np.asarray(store.attrs["world_from_map"], float))
    m = xy @ inv[:2, :2].T + inv[:2, 3]
    origin = store.attrs["map"].get("origin_lonlat")
    return enu_to_geodetic(m, tuple(origin)) if origin else m


def _digits(store: TileStore) -> int:
    """Decimals that keep a millimetre in the map's own units: 9 for degrees, more for unitless maps whose unit is
    many metres (ICPARK: 115,944 m per unit, so 4 decimals were 12 m and spaces collapsed to 1-3 points)."""
    m = store.attrs["map"]
    if m.get("origin_lonlat"):
        return 9
    mpu = m.get("metres_per_unit") or 1.0
    return max(4, math.ceil(math.log10(mpu * 1e3)))


def occupancy_geojson(store: TileStore) -> dict:
    """One Feature per parking space (id = the map's stable id) with its state, confidence and times."""
    spaces, changes = store.read_occupancy()
    geodetic = bool(store.attrs["map"].get("origin_lonlat"))
    digits = _digits(store)
    features = []
    for s in store.spaces():
        st = spaces.get(s["id"]) or vars(SpaceState())
        ring = _to_map(store, np.asarray(s["polygon"], float)[:, :2])
        ring = np.vstack([ring, ring[:1]]) if not np.allclose(ring[0], ring[-1]) else ring
        features.append({"type": "Feature", "id": s["id"],
                         "properties": {"id": s["id"], "name": s.get("name"), "state": st.get("state", UNKNOWN),
                                        "confidence": st.get("confidence", 0.0),
                                        "last_observed_ns": st.get("last_observed_ns"),
                                        "last_change_ns": st.get("last_change_ns"),
                                        "observations": st.get("observations", 0)},
                         "geometry": {"type": "Polygon", "coordinates": [np.round(ring, digits).tolist()]}})
    counts = {k: sum(f["properties"]["state"] == k for f in features) for k in ("occupied", "free", "unknown")}
    return {"type": "FeatureCollection",
            "frame": "WGS84 longitude, latitude" if geodetic else (
                "the map's local_x / local_y metres" if store.attrs["map"].get("units") == "local"
                else "the map's own coordinates (map units)"),
            "source": store.attrs["map"].get("source"), "counts": counts, "changes": len(changes),
            "features": features}

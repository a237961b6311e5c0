"""The OSM-aligned tile grid: tile (i, j) covers [i S, (i+1) S) x [j S, (j+1) S) in world metres, key ``<i>_<j>``."""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from parkingtwin.errors import InputError

__all__ = ["TileId", "TileGrid", "tile_key", "parse_tile_key"]

TileId = tuple[int, int]
_KEY = re.compile(r"^(-?\d+)_(-?\d+)$")


def tile_key(tile: TileId) -> str:
    """``(i, j)`` -> ``"i_j"``."""
    return f"{tile[0]}_{tile[1]}"


def parse_tile_key(key: str) -> TileId:
    """``"i_j"`` -> ``(i, j)``; anything else is an InputError."""
    m = _KEY.match(key)
    if not m:
        raise InputError(key, "not a tile key", "tile keys look like 3_12")
    return int(m.group(1)), int(m.group(2))


@dataclass(frozen=True)
class TileGrid:
    """A square grid of ``size_m`` tiles over world x, y, limited to ``ni`` x ``nj`` tiles from the origin."""

    size_m: float
    ni: int
    nj: int

    @staticmethod
    def covering(bounds: tuple[float, float, float, float], size_m: float) -> "TileGrid":
        """The grid whose tiles cover ``bounds`` (world metres, min corner at or above the origin)."""
        return TileGrid(size_m, max(1, int(np.ceil(bounds[2] / size_m))), max(1, int(np.ceil(bounds[3] / size_m))))

    def bounds(self, tile: TileId) -> tuple[float, float, float, float]:
        i, j = tile
        s = self.size_m
        return (i * s, j * s, (i + 1) * s, (j + 1) * s)

    def contains(self, tile: TileId) -> bool:
        return 0 <= tile[0] < self.ni and 0 <= tile[1] < self.nj

    def all(self) -> list[TileId]:
        return [(i, j) for i in range(self.ni) for j in range(self.nj)]

    def tile_of(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) world metres -> (N, 2) int64 tile indices (not clipped to the grid)."""
        return np.floor(np.asarray(xy) / self.size_m).astype(np.int64)

    def neighbours(self, tile: TileId, ring: int = 1) -> list[TileId]:
        """Tiles within ``ring`` of ``tile`` (the tile itself excluded), inside the grid."""
        i, j = tile
        return [(a, b) for a in range(i - ring, i + ring + 1) for b in range(j - ring, j + ring + 1)
                if (a, b) != tile and self.contains((a, b))]

    def in_bbox(self, bbox: tuple[float, float, float, float]) -> list[TileId]:
        """Tiles of the grid that intersect the world box ``bbox`` = (x0, y0, x1, y1)."""
        lo, hi = self.tile_of(np.array([bbox[:2]]))[0], self.tile_of(np.array([bbox[2:]]))[0]
        return [(i, j) for i in range(max(lo[0], 0), min(hi[0], self.ni - 1) + 1)
                for j in range(max(lo[1], 0), min(hi[1], self.nj - 1) + 1)]

    def in_frustum(self, T_wc: np.ndarray, K: np.ndarray, width: int, height: int, max_depth: float,
                   existing: set[TileId] | None = None) -> list[TileId]:
        """Tiles a camera can see up to ``max_depth`` metres: those that meet the frustum's footprint on the floor plan.

        Args:
            T_wc: (4, 4) camera-to-world. K: (3, 3) intrinsics. width, height: image size in pixels.
            existing: when given, only these tiles are returned (the grid's non-empty tiles).
        """
        from shapely.geometry import MultiPoint, box

        corners = np.array([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], float)
        rays = np.column_stack([(corners[:, 0] - K[0, 2]) / K[0, 0], (corners[:, 1] - K[1, 2]) / K[1, 1], np.ones(4)])
        far = rays * max_depth
        pts_c = np.vstack([np.zeros(3), far])
        pts_w = pts_c @ T_wc[:3, :3].T + T_wc[:3, 3]
        hull = MultiPoint(pts_w[:, :2]).convex_hull
        tiles = self.in_bbox(hull.bounds)
        out = [t for t in tiles if hull.intersects(box(*self.bounds(t)))]
        return [t for t in out if t in existing] if existing is not None else out

"""Surface samples: the texels that carry colour. Their positions follow from tile, surface and index; none is stored.

Floor texels of tile (i, j) form an N x N grid (N = S / floor_texel): texel ``[v, u]`` sits at
``(x0 + (u + 0.5) s, y0 + (v + 0.5) s, 0)``; ``floor_mask[v, u]`` says whether it lies on free floor.
Ceiling texels form the same kind of grid at ``ceiling_texel_m`` (z = H; none when the twin has no ceiling).
Wall texels run along each wall segment ``a -> b`` (free space on its left): ``n_u = ceil(|b - a| / s)`` columns
and ``n_v = ceil(H / s)`` rows, texel ``(k, u, v)`` at ``a + (u + 0.5) / n_u (b - a)``, height ``(v + 0.5) H / n_v``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
import torch
from shapely.geometry.base import BaseGeometry

from .sdf import Raster, rasterize

__all__ = ["SampleKind", "TileSamples", "floor_mask", "floor_positions", "tile_samples", "wall_layout",
           "wall_positions"]


class SampleKind(IntEnum):
    """The surface samples' accumulators, in their order: a tile's floor, wall and ceiling texels."""

    FLOOR = 0
    WALL = 1
    CEILING = 2


@dataclass
class TileSamples:
    """The sample layout of one tile.

    floor_mask: (N, N) bool, row v along +y, column u along +x. walls: (W, 2, 2) float64 wall segments.
    wall_columns: (W,) int64 texel columns per segment. floor_texel_m, wall_texel_m: spacings; wall_rows: rows per wall.
    ceiling_mask: (Nc, Nc) bool as ``floor_mask`` at ``ceiling_texel_m`` ((0, 0): no ceiling).
    """

    origin: tuple[float, float]
    floor_texel_m: float
    floor_mask: np.ndarray
    walls: np.ndarray
    wall_columns: np.ndarray
    wall_rows: int
    height_m: float
    ceiling_texel_m: float = 0.0
    ceiling_mask: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), bool))

    @property
    def n_floor(self) -> int:
        return int(self.floor_mask.sum())

    @property
    def n_ceiling(self) -> int:
        return int(self.ceiling_mask.sum())

    @property
    def n_wall(self) -> int:
        return int(self.wall_columns.sum()) * self.wall_rows


def floor_mask(free_t: BaseGeometry, origin: tuple[float, float], size_m: float, texel_m: float) -> np.ndarray:
    """(N, N) bool: floor texels of a tile whose centre lies on free floor."""
    n = int(round(size_m / texel_m))
    return rasterize(free_t, Raster(origin[0], origin[1], texel_m, n, n))


def wall_layout(walls: np.ndarray, texel_m: float, height_m: float) -> tuple[np.ndarray, int]:
    """Texel columns of each wall segment (W,) int64 and the rows of every wall: the one rule for both."""
    length = np.linalg.norm(walls[:, 1] - walls[:, 0], axis=1) if len(walls) else np.zeros(0)
    return np.maximum(1, np.ceil(length / texel_m - 1e-9)).astype(np.int64), int(np.ceil(height_m / texel_m - 1e-9))


def tile_samples(free_t: BaseGeometry, walls: np.ndarray, origin: tuple[float, float], size_m: float,
                 floor_texel_m: float, wall_texel_m: float, height_m: float,
                 ceiling_texel_m: float | None = None) -> TileSamples:
    """The tile's layout; ``ceiling_texel_m`` None: no ceiling samples."""
    cols, rows = wall_layout(walls, wall_texel_m, height_m)
    ceiling = (floor_mask(free_t, origin, size_m, ceiling_texel_m) if ceiling_texel_m
               else np.zeros((0, 0), bool))
    return TileSamples(origin, floor_texel_m, floor_mask(free_t, origin, size_m, floor_texel_m), walls, cols, rows,
                       height_m, ceiling_texel_m or 0.0, ceiling)


def floor_positions(samples: TileSamples, device: torch.device | str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """World positions of the tile's valid floor texels.

    Returns:
        xyz: (M, 3) float32 metres, and index: (M,) int64 flat texel index ``v * N + u``.
    """
    mask = torch.as_tensor(samples.floor_mask, device=device)
    n = mask.shape[0]
    index = torch.nonzero(mask.reshape(-1)).squeeze(1)
    v, u = index // n, index % n
    s = samples.floor_texel_m
    xyz = torch.stack(
        [
            samples.origin[0] + (u + 0.5) * s,
            samples.origin[1] + (v + 0.5) * s,
            torch.zeros_like(u, dtype=torch.float64),
        ],
        1,
    )
    return xyz.float(), index


def wall_positions(samples: TileSamples, device: torch.device | str = "cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """World positions and normals of the tile's wall texels, in segment, column, row order.

    Returns:
        xyz: (M, 3) float32 metres and normal: (M, 3) float32 unit vectors pointing into free space.
    """
    walls = torch.as_tensor(samples.walls, dtype=torch.float64, device=device)
    cols = torch.as_tensor(samples.wall_columns, device=device)
    if len(walls) == 0:
        return torch.zeros((0, 3), device=device), torch.zeros((0, 3), device=device)
    seg = torch.repeat_interleave(torch.arange(len(walls), device=device), cols)
    start = torch.cumsum(cols, 0) - cols
    u = torch.arange(int(cols.sum()), device=device) - start[seg]
    t = (u + 0.5) / cols[seg]
    a, b = walls[seg, 0], walls[seg, 1]
    xy = a + t[:, None] * (b - a)
    d = b - a
    normal_xy = torch.stack([-d[:, 1], d[:, 0]], 1) / torch.linalg.norm(d, dim=1, keepdim=True).clamp_min(1e-12)
    rows = samples.wall_rows
    z = (torch.arange(rows, device=device, dtype=torch.float64) + 0.5) * samples.height_m / rows
    xyz = torch.cat([xy[:, None].expand(-1, rows, -1), z[None, :, None].expand(len(xy), -1, -1)], 2).reshape(-1, 3)
    normal = torch.cat([normal_xy, torch.zeros_like(normal_xy[:, :1])], 1)[:, None].expand(-1, rows, -1).reshape(-1, 3)
    return xyz.float(), normal.float()

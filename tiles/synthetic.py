"""Synthetic frame updates for tests and benchmarks of the store: what a frame would add, without a camera model.

An update is, for each tile a camera at ``xy`` would see, a patch of floor texels, wall and ceiling samples around it
with
colours from a fixed procedural pattern (so that the twin converges) under a per-frame exposure gain.
"""

from __future__ import annotations

import numpy as np
import torch

from parkingtwin.fusion import observation_sums
from parkingtwin.geometry import Surface

from .grid import TileId
from .store import TileStore

__all__ = ["synthetic_update"]


def synthetic_update(store: TileStore, xy: np.ndarray, rng: np.random.Generator, radius_m: float = 10.0,
                     per_tile: int = 20_000, device: str = "cpu") -> dict[TileId, tuple]:
    """Observations of the tiles within ``radius_m`` of ``xy`` (world metres).

    Returns:
        tile -> (floor_index (M,), floor_sums (M, C), wall_index (K,), wall_sums (K, C), ceiling_index (L,),
        ceiling_sums (L, C)); the ceiling's are empty when the store has no ceiling.
    """
    n = store.floor_n
    texel = store.geometry.floor_texel_m
    S = store.grid.size_m
    gain = float(np.exp(rng.normal(0.0, 0.3)))
    out = {}
    existing = set(store.tiles)
    for tile in store.grid.in_bbox((xy[0] - radius_m, xy[1] - radius_m, xy[0] + radius_m, xy[1] + radius_m)):
        if tile not in existing:
            continue
        u = rng.integers(0, n, per_tile)
        v = rng.integers(0, n, per_tile)
        wx, wy = tile[0] * S + (u + 0.5) * texel, tile[1] * S + (v + 0.5) * texel
        d = np.hypot(wx - xy[0], wy - xy[1])
        keep = d < radius_m
        u, v, wx, wy, d = u[keep], v[keep], wx[keep], wy[keep], d[keep]
        base = np.stack([0.45 + 0.1 * np.sin(wx), 0.45 + 0.1 * np.cos(wy), 0.4 + 0.3 * ((wx * 2).astype(int) % 2)], 1)
        rgb = torch.as_tensor(np.clip(base * gain, 0, 1), dtype=torch.float32, device=device)
        w = torch.as_tensor(1.0 / (1.0 + (d / 5.0) ** 2), dtype=torch.float32, device=device)
        floor_index = torch.as_tensor(v * n + u, dtype=torch.int64, device=device)
        n_wall = store.wall_count(tile)
        k = min(per_tile // 10, n_wall)
        wall_index = torch.as_tensor(rng.integers(0, max(n_wall, 1), k), dtype=torch.int64, device=device)
        wall_rgb = torch.full((k, 3), 0.7 * min(gain, 1.4), device=device)
        nc = store.ceiling_n
        m = per_tile // 4 if nc else 0  # the ceiling's texels are coarser: fewer observations
        ceiling_index = torch.as_tensor((v[:m] * nc // n) * nc + u[:m] * nc // n, dtype=torch.int64, device=device)
        ceiling_rgb = torch.full((len(ceiling_index), 3), 0.8 * min(gain, 1.2), device=device)
        out[tile] = {
            Surface.FLOOR: (floor_index, observation_sums(rgb, w)),
            Surface.WALL: (wall_index, observation_sums(wall_rgb, torch.ones(k, device=device))),
            Surface.CEILING: (ceiling_index, observation_sums(ceiling_rgb, w[:m])),
        }
    return out

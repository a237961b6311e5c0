"""Bake: accumulators to colours, seams smoothed with a one-tile halo, and a tile GLB stamped with its version.

The floor becomes a texture at the sample resolution (one texel per floor sample), the walls a texture atlas with one
strip per wall segment, the ceiling a texture as the floor's; samples never observed show the map's drawing (floor) or
a neutral colour (walls, ceiling). Seams are smoothed on the floor only: the ceiling carries no painted lines whose
lighting seams a viewer follows, and its colours are resolved as fused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from parkingtwin.fusion import resolve
from parkingtwin.geometry import Surface, TileMesh, TileSamples
from parkingtwin.geometry.paint import plan_texture
from parkingtwin.seams import SeamParams, seam_mask, seam_smooth

from .export import SURFACE_RGB, tile_scene
from .grid import TileId, tile_key
from .state import TileState
from .store import TileStore

__all__ = ["BakedTile", "floor_colours", "bake_tile", "wall_atlas", "baked_scene"]

BandGetter = Callable[[TileId, slice, slice], torch.Tensor]  # (tile, rows, columns) -> (C, h, w) floor sums


@dataclass
class BakedTile:
    """floor: (N, N, 3) uint8, row 0 at the tile's max y. atlas: (Ha, Wa, 3) uint8 wall texture; wall_uv: (4 W, 2)
    texture coordinates of the wall vertices (corners a0, b0, bH, aH of each segment, OpenGL v up)."""

    tile: TileId
    version: int
    frames: int
    floor: np.ndarray
    atlas: np.ndarray
    wall_uv: np.ndarray
    observed_floor: int
    observed_wall: int
    floor_observed: np.ndarray  # (N, N) bool, row v along +y
    wall_rgb: np.ndarray  # (M, 3) uint8 resolved wall colours
    wall_observed: np.ndarray  # (M,) bool
    ceiling: np.ndarray | None = None  # (Nc, Nc, 3) uint8, row 0 at the tile's max y (None: no ceiling)
    ceiling_observed: np.ndarray | None = None  # (Nc, Nc) bool, row v along +y


def floor_colours(state: TileState, n: int, mode: str = "C") -> tuple[torch.Tensor, torch.Tensor]:
    """(N, N, 3) sRGB in [0, 1] (row v along +y) and (N, N) observed."""
    rgb, observed = resolve(state.floor, mode)
    return rgb.reshape(n, n, 3), observed.reshape(n, n)


def _halo_floor(store: TileStore, tile: TileId, state: TileState, band: BandGetter, mode: str, r: int):
    """The tile's floor colours padded by ``r`` texels taken from its neighbours' committed or cached states."""
    n = store.floor_n
    rgb = torch.zeros((n + 2 * r, n + 2 * r, 3), device=state.floor.device)
    obs = torch.zeros((n + 2 * r, n + 2 * r), dtype=torch.bool, device=state.floor.device)
    existing = set(store.tiles)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            nb = (tile[0] + di, tile[1] + dj)
            if nb != tile and nb not in existing:
                continue
            # rows run along +y (j), columns along +x (i); of a neighbour only the band nearest this tile is resolved
            ys = slice(0, n) if dj == 0 else (slice(n - r, n) if dj < 0 else slice(0, r))
            xs = slice(0, n) if di == 0 else (slice(n - r, n) if di < 0 else slice(0, r))
            ty = slice(r, r + n) if dj == 0 else (slice(0, r) if dj < 0 else slice(r + n, 2 * r + n))
            tx = slice(r, r + n) if di == 0 else (slice(0, r) if di < 0 else slice(r + n, 2 * r + n))
            acc = state.floor.reshape(-1, n, n)[:, ys, xs] if nb == tile else band(nb, ys, xs)
            c, o = resolve(acc.reshape(acc.shape[0], -1).to(rgb.device), mode)
            h, w = acc.shape[1], acc.shape[2]
            rgb[ty, tx], obs[ty, tx] = c.reshape(h, w, 3), o.reshape(h, w)
    return rgb, obs


def wall_atlas(
    samples: TileSamples, rgb: np.ndarray, observed: np.ndarray, pad: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Shelf-pack the wall strips into one texture.

    Args:
        rgb: (M, 3) uint8 wall sample colours in segment, column, row order; observed: (M,) bool.

    Returns:
        atlas (Ha, Wa, 3) uint8 and wall_uv (4 W, 2) for the corners a0, b0, bH, aH of each segment.
    """
    cols, rows = samples.wall_columns, samples.wall_rows
    W = len(cols)
    if W == 0:
        return np.zeros((1, 1, 3), np.uint8), np.zeros((0, 2))
    width = max(1024, int(cols.max()) + 2 * pad)
    x, y, band = 0, 0, rows + 2 * pad
    place = np.zeros((W, 2), np.int64)
    for k, c in enumerate(cols):  # a shelf per band of strips, left to right
        if x + c + 2 * pad > width:
            x, y = 0, y + band
        place[k] = (x + pad, y + pad)
        x += int(c) + 2 * pad
    height = y + band
    atlas = np.empty((height, width, 3), np.uint8)
    atlas[:] = SURFACE_RGB[Surface.WALL]
    colour = np.where(observed[:, None], rgb, SURFACE_RGB[Surface.WALL])
    seg = np.repeat(np.arange(W), cols * rows)
    start = np.repeat(np.cumsum(cols) - cols, cols * rows) * rows
    local = np.arange(len(seg)) - start
    u, v = local // rows, local % rows
    atlas[place[seg, 1] + (rows - 1 - v), place[seg, 0] + u] = colour
    x0, x1 = place[:, 0], place[:, 0] + cols
    top, bottom = place[:, 1], place[:, 1] + rows
    corners = np.stack([np.stack([x0, bottom], 1), np.stack([x1, bottom], 1), np.stack([x1, top], 1),
                        np.stack([x0, top], 1)], 1).reshape(-1, 2).astype(np.float64)
    uv = np.column_stack([corners[:, 0] / width, 1.0 - corners[:, 1] / height])
    return atlas, uv


def bake_tile(store: TileStore, tile: TileId, state: TileState, band: BandGetter | None = None, mode: str = "C",
              seams: SeamParams | None = SeamParams()) -> BakedTile:
    """Colours of one tile; ``band`` reads the neighbours' floor sums for the seam halo (default: the bands of
    their committed states, read from the store)."""
    get = band or (lambda t, ys, xs: store.load_floor_band(t, ys, xs, state.floor.device))
    n = store.floor_n
    samples = store.samples(tile)
    texel = samples.floor_texel_m
    if seams is not None:
        r = max(1, int(math.ceil(seams.radius_sigmas * seams.sigma_s_m / texel)))
        rgb, obs = _halo_floor(store, tile, state, get, mode, r)
        valid = obs
        mask = seam_mask(rgb, valid, seams)
        mask[:r] = mask[-r:] = False
        mask[:, :r] = mask[:, -r:] = False
        rgb = seam_smooth(rgb, valid, texel, seams, mask)[r:r + n, r:r + n]
        obs = obs[r:r + n, r:r + n]
    else:
        rgb, obs = floor_colours(state, n, mode)
    spaces, marks = store.plan_geometry()
    image = plan_texture(spaces, marks, store.grid.bounds(tile), texel)  # row 0 at max y
    fused = (rgb.clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()[::-1]
    observed = obs.cpu().numpy()[::-1]
    image[observed] = fused[observed]
    wrgb, wobs = resolve(state.wall, mode)
    wall_rgb, wall_obs = (wrgb.clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy(), wobs.cpu().numpy()
    atlas, uv = wall_atlas(samples, wall_rgb, wall_obs)
    ceiling, ceiling_obs = None, None
    nc = samples.ceiling_mask.shape[0]
    if nc:
        crgb, cobs = resolve(state.ceiling, mode)
        ceiling_obs = cobs.reshape(nc, nc).cpu().numpy()
        c = (crgb.clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy().reshape(nc, nc, 3)
        ceiling = np.where(ceiling_obs[..., None], c, SURFACE_RGB[Surface.CEILING])[::-1].copy()
    return BakedTile(tile, state.version, state.frames, image, atlas, uv, int(observed.sum()), int(wall_obs.sum()),
                     obs.cpu().numpy(), wall_rgb, wall_obs, ceiling, ceiling_obs)


def baked_scene(store: TileStore, baked: BakedTile, texture: str = "png") -> list:
    """The tile as trimesh parts (z-up) with its floor texture, wall atlas and ceiling texture (written as
    ``texture``: png or jpeg)."""
    mesh: TileMesh = store.mesh(baked.tile)
    return tile_scene(mesh, store.grid.bounds(baked.tile), baked.floor, name=tile_key(baked.tile),
                      wall_atlas=baked.atlas, wall_uv=baked.wall_uv, ceiling_texture=baked.ceiling, texture=texture)

"""Bake: accumulators to colours, seams smoothed with a one-tile halo, and a tile GLB stamped with its version.

The floor becomes a texture at the sample resolution (one texel per floor sample), the walls a texture atlas with one
strip per wall segment, the ceiling a texture as the floor's. A texel shows its first tier of fused colour (the
paper's), else its second (grazing views, :mod:`parkingtwin.fusion`); a texel neither saw takes a colour inferred from
the seen texels of its texture (:mod:`parkingtwin.inpaint`) over the prior: the map's drawing (floor) or a neutral
colour (walls, ceiling); a texture nothing saw shows the prior. Each texel's :class:`TexelState` is kept beside the
colours. Seams of the first tier are smoothed, and unseen texels inferred, across tile borders: the floor and the
ceiling with a halo of the neighbours' texels, a wall strip the border cuts with the strip it runs on into
(:mod:`parkingtwin.tiles.wall_halo`). An incremental bake resolves the floor and the ceiling around their change, and
the walls in the columns around theirs. The walls are inferred along the walls (the strips end to end, row by row),
not across the atlas, whose packing puts unrelated strips side by side.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from parkingtwin.fusion import ColourMode, resolve_tiers
from parkingtwin.geometry import Surface, TileMesh, TileSamples
from parkingtwin.geometry.paint import PALETTE, plan_texture
from parkingtwin.inpaint import infer_unseen, prior_kinds
from parkingtwin.seams import SeamParams, seam_mask, seam_radius, seam_smooth
from parkingtwin.texels import TexelState

from .export import SURFACE_RGB, tile_scene
from .grid import TileId, tile_key
from .prior_gain import prior_gain, prior_rgb
from .state import Changes, Rect, TileState
from .store import TileStore
from .wall_halo import WallGetter, Window, bordered_walls, infer_columns, wall_windows, window_samples

__all__ = ["BakeOptions", "BakedTile", "Halo", "bake_tile", "infer_parts", "changed_parts", "wall_atlas",
           "baked_scene", "neighbour_reach", "texel_states"]

BandGetter = Callable[[TileId, slice, slice], torch.Tensor]  # (tile, rows, columns) -> (C, h, w) floor sums


@dataclass(frozen=True)
class FloorPrior:
    """The map's drawing over a tile's floor and ``r`` texels around it, where the inference reads the neighbours'
    seen texels too: image (N + 2r, N + 2r, 3) uint8, row 0 at max y; kinds (N + 2r, N + 2r) uint8 each texel's
    colour of the drawing (:func:`parkingtwin.inpaint.prior_kinds`). A tile's drawing never changes: made at its
    first bake, shared by the next."""

    image: np.ndarray
    kinds: np.ndarray
    r: int


@dataclass
class BakedTile:
    """floor: (N, N, 3) uint8, row 0 at the tile's max y. atlas: (Ha, Wa, 3) uint8 wall texture; wall_uv: (4 W, 2)
    texture coordinates of the wall vertices (corners a0, b0, bH, aH of each segment, OpenGL v up). The states are
    :class:`TexelState` codes; ``*_observed`` the first tier's texels."""

    tile: TileId
    version: int
    frames: int
    floor: np.ndarray
    atlas: np.ndarray
    wall_uv: np.ndarray
    observed_floor: int  # texels of the first tier
    observed_wall: int
    floor_state: np.ndarray  # (N, N) uint8, row v along +y
    wall_rgb: np.ndarray  # (M, 3) uint8 the wall samples' colours as shown
    wall_state: np.ndarray  # (M,) uint8
    atlas_state: np.ndarray  # (Ha, Wa) uint8, as the atlas
    floor_prior: np.ndarray  # (N, N, 3) uint8 the map's drawing, as ``floor`` (shared by a tile's bakes)
    floor_halo: FloorPrior  # the drawing with its border, for the inference (shared too)
    ceiling: np.ndarray | None = None  # (Nc, Nc, 3) uint8, row 0 at the tile's max y (None: no ceiling)
    ceiling_state: np.ndarray | None = None  # (Nc, Nc) uint8, row v along +y

    @property
    def floor_observed(self) -> np.ndarray:
        """(N, N) bool the first tier's floor texels, row v along +y."""
        return self.floor_state == TexelState.OBSERVED

    @property
    def wall_observed(self) -> np.ndarray:
        """(M,) bool."""
        return self.wall_state == TexelState.OBSERVED

    @property
    def ceiling_observed(self) -> np.ndarray | None:
        """(Nc, Nc) bool, row v along +y."""
        return None if self.ceiling_state is None else self.ceiling_state == TexelState.OBSERVED


def _span(target: tuple[int, int], source0: int, window: tuple[int, int]) -> tuple[slice, slice] | None:
    """A block's rows ``target`` (padded grid) read from rows ``source0``...: the part inside ``window``, as (rows
    of the source, rows of the window); None when they do not meet."""
    a, b = max(target[0], window[0]), min(target[1], window[1])
    if a >= b:
        return None
    off = source0 - target[0]
    return slice(a + off, b + off), slice(a - window[0], b - window[0])


@dataclass(frozen=True)
class GridSums:
    """A tile's (n, n) texel grid (its floor or its ceiling) and where its sums are read: ``band`` reads the tile's
    and its neighbours' sums of that grid, resolved in colour ``mode`` on ``device``."""

    store: TileStore
    tile: TileId
    n: int
    device: torch.device
    band: BandGetter
    mode: ColourMode


def _halo_grid(g: GridSums, r: int, window: Rect | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The colours of the grid padded by ``r`` texels taken from its neighbours' states: (h, w, 3) sRGB and (h, w)
    uint8 :class:`TexelState` (OBSERVED, FALLBACK or PRIOR) over ``window`` (rows y0, y1 and columns x0, x1 of the
    padded (n + 2r)^2 grid; default all of it)."""
    store, tile, n, device, band, mode = g.store, g.tile, g.n, g.device, g.band, g.mode
    y0, y1, x0, x1 = window or (0, n + 2 * r, 0, n + 2 * r)
    rgb = torch.zeros((y1 - y0, x1 - x0, 3), device=device)
    obs = torch.zeros((y1 - y0, x1 - x0), dtype=torch.uint8, device=device)
    existing = set(store.tiles)
    # per offset: the padded rows (or columns) the block fills and the first source row it reads
    spans = {-1: ((0, r), n - r), 0: ((r, r + n), 0), 1: ((r + n, 2 * r + n), 0)}
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            nb = (tile[0] + di, tile[1] + dj)
            if nb != tile and nb not in existing:
                continue
            # rows run along +y (j), columns along +x (i); of a neighbour only the band nearest this tile is resolved
            rows, cols = _span(*spans[dj], (y0, y1)), _span(*spans[di], (x0, x1))
            if rows is None or cols is None:
                continue
            (ys, ty), (xs, tx) = rows, cols
            acc = band(nb, ys, xs)
            c, o = resolve_tiers(acc.reshape(acc.shape[0], -1).to(rgb.device), mode)
            h, w = acc.shape[1], acc.shape[2]
            rgb[ty, tx], obs[ty, tx] = c.reshape(h, w, 3), o.reshape(h, w)
    return rgb, obs


def _smoothed_grid(g: GridSums, texel: float, seams: SeamParams, window: Rect,
                   out: Rect) -> tuple[torch.Tensor, torch.Tensor]:
    """The colours of the grid (``texel`` metres) over ``window`` of the padded grid ((h, w, 3) sRGB, (h, w) uint8
    state), the first tier's seam-smoothed only within ``out`` (tile texels); exact (as over the whole tile) at least
    2r + 1 texels inside the window's edges where they are not the grid's."""
    n, r = g.n, seam_radius(seams, texel)
    rgb, state = _halo_grid(g, r, window)
    valid = state == TexelState.OBSERVED  # the second tier is shown as fused: neither smoothed nor a neighbour
    mask = seam_mask(rgb, valid, seams)
    y0, y1, x0, x1 = window  # the halo's texels are not smoothed: they are the neighbours'
    mask[: max(r - y0, 0)] = False
    mask[max(n + r - y0, 0):] = False
    mask[:, : max(r - x0, 0)] = False
    mask[:, max(n + r - x0, 0):] = False
    keep = torch.zeros_like(mask)  # what is read of the result: smoothing elsewhere would be thrown away
    keep[out[0] + r - y0:out[1] + r - y0, out[2] + r - x0:out[3] + r - x0] = True
    return seam_smooth(rgb, valid, texel, seams, mask & keep), state


def _changed_window(g: GridSums, texel: float, seams: SeamParams, rect: Rect) -> tuple[torch.Tensor, torch.Tensor,
                                                                                       Rect]:
    """The grid's colours ((h, w, 3) sRGB) and states ((h, w) uint8) over ``out``, the texels a change of ``rect``
    can reach (within the seam radius r of it), resolved and smoothed as over the whole grid; and ``out``."""
    n, r = g.n, seam_radius(seams, texel)
    v0, v1, u0, u1 = rect
    m = 2 * r + 1  # what a texel within r of the change reads: colours within r, variances within 1 more
    window = (max(v0 + r - m, 0), min(v1 + r + m, n + 2 * r), max(u0 + r - m, 0), min(u1 + r + m, n + 2 * r))
    out = (max(v0 - r, 0), min(v1 + r, n), max(u0 - r, 0), min(u1 + r, n))
    rgb, obs = _smoothed_grid(g, texel, seams, window, out)
    ys = slice(out[0] + r - window[0], out[1] + r - window[0])
    xs = slice(out[2] + r - window[2], out[3] + r - window[2])
    return rgb[ys, xs], obs[ys, xs], out


def _paste(image: np.ndarray, states: np.ndarray, rgb: torch.Tensor, obs: torch.Tensor, out: Rect) -> None:
    """Write the seen texels of ``out`` (``rgb`` (h, w, 3) sRGB, ``obs`` (h, w) uint8 state, rows along +v) into a
    texture (``image`` (n, n, 3) uint8, row 0 at max v) and its ``states`` (n, n); the unseen keep what they show
    (the prior, or the last inference)."""
    n = states.shape[0]
    fused, o = _bytes(rgb), obs.cpu().numpy()
    v0, v1, u0, u1 = out
    seen = o != TexelState.PRIOR
    rows = image[n - v1:n - v0][::-1, u0:u1]  # a view: image row n - 1 - v holds texel row v
    rows[seen] = fused[seen]
    states[v0:v1, u0:u1] = np.where(seen, o, states[v0:v1, u0:u1])


def neighbour_reach(tile: TileId, changed: Rect, n: int, r: int) -> dict[TileId, Rect]:
    """The floor texels of the neighbouring tiles whose bake a change of ``changed`` (in ``tile``) alters: those
    within ``r`` (:func:`parkingtwin.seams.seam_radius`) of it across a border, in each neighbour's own texels."""
    v0, v1, u0, u1 = changed[0] - r, changed[1] + r, changed[2] - r, changed[3] + r
    out = {}
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di == dj == 0:
                continue
            a, b = max(v0 - dj * n, 0), min(v1 - dj * n, n)
            c, d = max(u0 - di * n, 0), min(u1 - di * n, n)
            if a < b and c < d:
                out[(tile[0] + di, tile[1] + dj)] = (a, b, c, d)
    return out


@functools.lru_cache(maxsize=64)  # a demo tile's: 1.2 MB
def _atlas_layout(cols_bytes: bytes, rows: int, pad: int) -> tuple[np.ndarray, np.ndarray, tuple[int, int], np.ndarray]:
    """The shelf packing of wall strips of these widths (a tile's walls do not change: cached by their widths):
    each sample's atlas (row, column), the atlas shape and the wall uv."""
    cols = np.frombuffer(cols_bytes, np.int64)
    W = len(cols)
    width = max(1024, int(cols.max()) + 2 * pad)
    x, y, band = 0, 0, rows + 2 * pad
    place = np.zeros((W, 2), np.int64)
    for k, c in enumerate(cols):  # a shelf per band of strips, left to right
        if x + c + 2 * pad > width:
            x, y = 0, y + band
        place[k] = (x + pad, y + pad)
        x += int(c) + 2 * pad
    height = y + band
    seg = np.repeat(np.arange(W), cols * rows)
    start = np.repeat(np.cumsum(cols) - cols, cols * rows) * rows
    local = np.arange(len(seg)) - start
    u, v = local // rows, local % rows
    at = np.stack([place[seg, 1] + (rows - 1 - v), place[seg, 0] + u]).astype(np.int32)
    x0, x1 = place[:, 0], place[:, 0] + cols
    top, bottom = place[:, 1], place[:, 1] + rows
    corners = np.stack([np.stack([x0, bottom], 1), np.stack([x1, bottom], 1), np.stack([x1, top], 1),
                        np.stack([x0, top], 1)], 1).reshape(-1, 2).astype(np.float64)
    uv = np.column_stack([corners[:, 0] / width, 1.0 - corners[:, 1] / height])
    return at[0], at[1], (height, width), uv


@functools.lru_cache(maxsize=64)
def _pads(cols_bytes: bytes, rows: int, pad: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The atlas rows and columns of the strips' pads and the sample each repeats: the nearest of its strip's edge
    (what texture filtering reads at a strip's edge; the strips' pads do not overlap)."""
    ay, ax = _atlas_layout(cols_bytes, rows, pad)[:2]
    cols = np.frombuffer(cols_bytes, np.int64)
    seg = np.repeat(np.arange(len(cols)), cols * rows)
    local = np.arange(len(seg)) - np.repeat(np.cumsum(cols) - cols, cols * rows) * rows
    u, v = local // rows, rows - 1 - local % rows  # the column and the atlas row within the strip
    edge = np.flatnonzero((u == 0) | (u == cols[seg] - 1) | (v == 0) | (v == rows - 1))
    out = [], [], []
    for dy in range(-pad, pad + 1):
        for dx in range(-pad, pad + 1):
            du, dv = u[edge] + dx, v[edge] + dy
            outside = (du < 0) | (du >= cols[seg[edge]]) | (dv < 0) | (dv >= rows)
            for a, b in zip(out, (ay[edge] + dy, ax[edge] + dx, edge), strict=True):
                a.append(b[outside])
    return tuple(np.concatenate(a) for a in out)


def _layout(samples: TileSamples, pad: int = 1) -> tuple[np.ndarray, np.ndarray, tuple[int, int], np.ndarray]:
    """:func:`_atlas_layout` of a tile's walls."""
    return _atlas_layout(np.ascontiguousarray(samples.wall_columns, np.int64).tobytes(), int(samples.wall_rows), pad)


def wall_atlas(
    samples: TileSamples, rgb: np.ndarray, state: np.ndarray, pad: int = 1,
    prior: np.ndarray = SURFACE_RGB[Surface.WALL],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Shelf-pack the wall strips into one texture, the neutral wall colour ``prior`` (3,) uint8 where no tier saw
    a sample.

    Args:
        rgb: (M, 3) uint8 wall sample colours in segment, column, row order; state: (M,) uint8 their TexelState.

    Returns:
        atlas (Ha, Wa, 3) uint8, its state (Ha, Wa) uint8 and wall_uv (4 W, 2) for the corners a0, b0, bH, aH of each
        segment.
    """
    if len(samples.wall_columns) == 0:
        return np.zeros((1, 1, 3), np.uint8), np.zeros((1, 1), np.uint8), np.zeros((0, 2))
    ay, ax, shape, uv = _layout(samples, pad)
    atlas = np.empty((*shape, 3), np.uint8)
    atlas[:] = prior
    atlas_state = np.zeros(shape, np.uint8)
    shown = np.where(state[:, None] != TexelState.PRIOR, rgb, prior)
    atlas[ay, ax], atlas_state[ay, ax] = shown, state
    py, px, source = _pads(np.ascontiguousarray(samples.wall_columns, np.int64).tobytes(), int(samples.wall_rows), pad)
    atlas[py, px], atlas_state[py, px] = shown[source], state[source]
    return atlas, atlas_state, uv.copy()


def _floor_image(store: TileStore, tile: TileId, state: TileState, band: BandGetter, mode: ColourMode,
                 seams: SeamParams | None, previous: BakedTile | None, rect: Rect | None):
    """The floor's seen colours over its prior ((N, N, 3) uint8, row 0 at max y), their states ((N, N) uint8, row v
    along +y; unseen texels PRIOR, or INFERRED with the previous bake's inferred colour), the prior and the prior
    with its border (:class:`FloorPrior`): in full, or
    (given the tile's ``previous`` bake and the floor texels ``rect`` changed since; None: none) only around them."""
    n = store.floor_n
    texel = store.geometry.floor_texel_m
    incremental = previous is not None and seams is not None
    if incremental and rect is None:
        return previous.floor.copy(), previous.floor_state.copy(), previous.floor_prior, previous.floor_halo
    if seams is None:
        rgb, obs = resolve_tiers(state.floor, mode)
        rgb, obs, out = rgb.reshape(n, n, 3), obs.reshape(n, n), (0, n, 0, n)
    else:
        grid = GridSums(store, tile, n, state.floor.device, band, mode)
        rgb, obs, out = _changed_window(grid, texel, seams, rect if incremental else (0, n, 0, n))
    if incremental:
        image, states = previous.floor.copy(), previous.floor_state.copy()
        prior, halo = previous.floor_prior, previous.floor_halo
    else:
        prior, halo = _floor_prior(store, tile, seam_radius(seams or SeamParams(), texel), state.floor.device)
        image, states = prior.copy(), np.zeros((n, n), np.uint8)
    _paste(image, states, rgb, obs, out)
    return image, states, prior, halo


def _floor_prior(store: TileStore, tile: TileId, r: int, device: torch.device) -> tuple[np.ndarray, FloorPrior]:
    """The tile's drawing ((N, N, 3) uint8, row 0 at max y) and the drawing with a border of ``r`` texels (one
    drawing: the tile's is its middle, so that lines crossing the border are drawn alike on both)."""
    spaces, marks = store.plan_geometry()
    texel, n = store.geometry.floor_texel_m, store.floor_n
    x0, y0, x1, y1 = store.grid.bounds(tile)
    drawing = plan_texture(spaces, marks, (x0 - r * texel, y0 - r * texel, x1 + r * texel, y1 + r * texel), texel)
    kinds = prior_kinds(drawing, PALETTE, device)  # of the drawing's own colours, before the gain
    wide = np.clip(drawing * prior_gain(store, Surface.FLOOR) + 0.5, 0, 255).astype(np.uint8)
    return wide[r:r + n, r:r + n].copy(), FloorPrior(wide, kinds, r)


def _bordered(g: GridSums, image: np.ndarray, state: np.ndarray, under: np.ndarray,
              r: int) -> tuple[np.ndarray, np.ndarray]:
    """A bake's (n, n) texture of the grid (``image`` (n, n, 3) uint8 row 0 at max y, ``state`` (n, n) uint8 row v
    along +y) bordered by ``r`` texels of its neighbours' fused colours and states (as fused: their seams are not
    smoothed), ``under`` ((n + 2r, n + 2r, 3) uint8) where they saw nothing (their state PRIOR)."""
    n = g.n
    P = n + 2 * r
    out, st = under.copy(), np.zeros((P, P), np.uint8)
    out[r:r + n, r:r + n], st[r:r + n, r:r + n] = image, state
    for y0, y1, x0, x1 in ((0, r, 0, P), (r + n, P, 0, P), (r, r + n, 0, r), (r, r + n, r + n, P)):
        rgb, ring = _halo_grid(g, r, (y0, y1, x0, x1))
        st[y0:y1, x0:x1] = ring.cpu().numpy()
        out[P - y1:P - y0, x0:x1] = _bytes(rgb)[::-1]  # image row P - 1 - v holds texel row v
    return out, st


def _floor_inferred(store: TileStore, baked: BakedTile, band: BandGetter | None, mode: ColourMode,
                    device: torch.device) -> tuple[np.ndarray, np.ndarray]:
    """The floor's image and state with its unseen texels inferred from its seen ones and, with ``band``, its
    neighbours' within the border (so that an unseen stretch cut by a tile border takes one colour across it)."""
    n, halo = store.floor_n, baked.floor_halo
    r = halo.r if band is not None else 0
    if r:
        grid = GridSums(store, baked.tile, n, device, band, mode)
        image, state = _bordered(grid, baked.floor, baked.floor_state, halo.image, r)
    else:
        image, state = baked.floor, baked.floor_state
    c = slice(halo.r - r, halo.r + n + r)
    shown, st = _inferred(image, state, halo.image[c, c], device, halo.kinds[c, c])
    inner = slice(r, r + n)
    return np.ascontiguousarray(shown[inner, inner]), np.ascontiguousarray(st[inner, inner])


def _bytes(rgb: torch.Tensor) -> np.ndarray:
    """sRGB in [0, 1] as uint8."""
    return (rgb.clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()


def _carry_inferred(image: np.ndarray, state: np.ndarray, previous: np.ndarray | None,
                    previous_state: np.ndarray | None, flipped: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """A texture resolved again (``image`` (H, W, 3) uint8, ``state`` (H, W) uint8) with the ``previous`` bake's
    inferred colour where a texel is still unseen: a bake that leaves the inference for later (the live bake) shows
    the last inference there meanwhile, not the prior. ``flipped``: the image's rows run opposite to the state's."""
    if previous is None or previous_state is None or previous_state.shape != state.shape:
        return image, state
    keep = (state == TexelState.PRIOR) & (previous_state == TexelState.INFERRED)
    shown = keep[::-1] if flipped else keep
    return np.where(shown[..., None], previous, image), np.where(keep, previous_state, state)


def _wall_grid(store: TileStore, tile: TileId, rgb: np.ndarray, state: np.ndarray, band: WallGetter | None,
               mode: ColourMode, r: int, windows: list[Window] | None = None) -> tuple[np.ndarray, np.ndarray,
                                                                                np.ndarray, np.ndarray]:
    """The wall strips of ``windows`` (default every segment whole) on one grid, ``r`` texels apart (a filter of
    radius ``r`` reads one strip alone), each widened by up to ``r`` columns of the walls it runs on into where
    ``band`` reads their sums (:func:`parkingtwin.tiles.wall_halo.bordered_walls`; ``rgb`` (M, 3) uint8 and
    ``state`` (M,) uint8 the windows' samples): (Hg, Wg, 3) uint8, (Hg, Wg) uint8 state (PRIOR between the strips),
    and the rows and columns (M,) of the windows' samples in it."""
    samples = store.samples(tile)
    if band is not None:
        wide, wrgb, wstate, own = bordered_walls(store, tile, rgb, state, band, mode, r, windows)
    else:
        wide = np.asarray(samples.wall_columns, np.int64) if windows is None else np.array(
            [c1 - c0 for _, c0, c1 in windows], np.int64)
        wrgb, wstate, own = rgb, state, np.arange(len(rgb))
    ay, ax, shape, _ = _atlas_layout(np.ascontiguousarray(wide).tobytes(), samples.wall_rows, r)
    grid = np.zeros((*shape, 3), np.uint8)
    grid_state = np.zeros(shape, np.uint8)
    grid[ay, ax], grid_state[ay, ax] = wrgb, wstate
    return grid, grid_state, ay[own], ax[own]


@dataclass(frozen=True)
class WallSums:
    """A tile's walls and where the sums of the walls they run on into are read (``band``; None: nowhere), resolved
    in colour ``mode`` on ``device``."""

    store: TileStore
    tile: TileId
    device: torch.device
    band: WallGetter | None
    mode: ColourMode


def _walls_smoothed(w: WallSums, rgb: np.ndarray, state: np.ndarray, seams: SeamParams,
                    windows: list[Window] | None = None) -> np.ndarray:
    """(M, 3) uint8 the colours of the wall samples of ``windows`` (default every segment whole; ``rgb`` (M, 3)
    uint8, ``state`` (M,) uint8) with their seams smoothed within each strip and, where a strip runs on into a
    neighbour's, across the border."""
    store, tile, band, mode, device = w.store, w.tile, w.band, w.mode, w.device
    texel = store.geometry.wall_texel_m
    r = seam_radius(seams, texel)
    grid, grid_state, oy, ox = _wall_grid(store, tile, rgb, state, band, mode, r, windows)
    colours = torch.from_numpy(grid).to(device).float() / 255
    valid = torch.from_numpy(grid_state).to(device) == TexelState.OBSERVED
    mask = seam_mask(colours, valid, seams)
    keep = torch.zeros_like(mask)  # the continuing walls' columns are the neighbours': read, not smoothed
    keep[torch.as_tensor(oy, device=device), torch.as_tensor(ox, device=device)] = True
    return _bytes(seam_smooth(colours, valid, texel, seams, mask & keep))[oy, ox]


def _walls(store: TileStore, state: TileState, samples: TileSamples, mode: ColourMode, previous: BakedTile | None,
           span: tuple[int, int] | None, seams: SeamParams | None, band: WallGetter | None):
    """The wall atlas of seen colours (seams smoothed within each strip and across borders into the walls they run
    on into; unseen texels the ``previous`` bake's inference or the prior), its state and its uv. Given the
    ``previous`` bake, only the columns within the seam radius of the samples ``span`` changed since are resolved
    again (None: none, the previous bake's walls), as the floor around its change; else whole."""
    if previous is not None and span is None:
        return previous.atlas.copy(), previous.atlas_state.copy(), previous.wall_uv
    if previous is None or seams is None or not len(samples.wall_columns):
        return _walls_whole(store, state, samples, mode, previous, seams, band)
    r = seam_radius(seams, store.geometry.wall_texel_m)
    windows = wall_windows(samples, span, 2 * r + 1)  # what a column within r of the change reads, as the floor's
    idx = window_samples(samples, windows)
    wrgb, wstate = resolve_tiers(state.wall[:, torch.as_tensor(idx, device=state.wall.device)], mode)
    rgb, st = _bytes(wrgb), wstate.cpu().numpy()
    rgb = _walls_smoothed(WallSums(store, state.tile, state.wall.device, band, mode), rgb, st, seams, windows)
    reach = window_samples(samples, wall_windows(samples, span, r))  # the columns the change can reach
    shown = np.zeros(state.wall.shape[1], bool)
    shown[reach] = True
    take = shown[idx] & (st != TexelState.PRIOR)  # the unseen keep the last bake's colour: the prior or its inference
    atlas, atlas_state = previous.atlas.copy(), previous.atlas_state.copy()
    ay, ax = _layout(samples)[:2]
    atlas[ay[idx[take]], ax[idx[take]]], atlas_state[ay[idx[take]], ax[idx[take]]] = rgb[take], st[take]
    py, px, source = _pads(np.ascontiguousarray(samples.wall_columns, np.int64).tobytes(), int(samples.wall_rows), 1)
    pad = shown[source]  # the strips' pads repeat their edge samples
    atlas[py[pad], px[pad]] = atlas[ay[source[pad]], ax[source[pad]]]
    atlas_state[py[pad], px[pad]] = atlas_state[ay[source[pad]], ax[source[pad]]]
    return atlas, atlas_state, previous.wall_uv


def _walls_whole(store: TileStore, state: TileState, samples: TileSamples, mode: ColourMode, previous: BakedTile | None,
                 seams: SeamParams | None, band: WallGetter | None):
    """:func:`_walls` of every segment (a tile's walls are a few hundred thousand samples at most)."""
    wrgb, wstate = resolve_tiers(state.wall, mode)
    rgb, st = _bytes(wrgb), wstate.cpu().numpy()
    if seams is not None and len(samples.wall_columns):
        rgb = _walls_smoothed(WallSums(store, state.tile, state.wall.device, band, mode), rgb, st, seams)
    atlas, atlas_state, uv = wall_atlas(samples, rgb, st, prior=prior_rgb(store, Surface.WALL))
    atlas, atlas_state = _carry_inferred(atlas, atlas_state, *((previous.atlas, previous.atlas_state)
                                                              if previous is not None else (None, None)))
    return atlas, atlas_state, uv


def _ceiling(store: TileStore, state: TileState, nc: int, mode: ColourMode, previous: BakedTile | None,
             rect: Rect | None, seams: SeamParams | None, band: BandGetter):
    """The (Nc, Nc, 3) uint8 ceiling texture of seen colours, seams smoothed across the tile's borders (``band``
    reads the tile's and its neighbours' ceiling sums; row 0 at max y; unseen texels the ``previous`` bake's
    inference or the prior), and (Nc, Nc) uint8 state (row v along +y). Given the ``previous`` bake, only around the
    texels ``rect`` changed since (None: none, the previous bake's), as the floor; else whole."""
    last = previous if previous is not None and previous.ceiling is not None else None
    if last is not None and rect is None:
        return last.ceiling.copy(), last.ceiling_state.copy()
    texel = store.geometry.ceiling_texel_m
    if seams is None:
        crgb, cstate = resolve_tiers(state.ceiling, mode)
        rgb, obs, out = crgb.reshape(nc, nc, 3), cstate.reshape(nc, nc), (0, nc, 0, nc)
    else:
        grid = GridSums(store, state.tile, nc, state.ceiling.device, band, mode)
        rgb, obs, out = _changed_window(grid, texel, seams, rect if last is not None else (0, nc, 0, nc))
    if last is not None:  # the unseen keep the last bake's colour: the prior or its inference
        image, states = last.ceiling.copy(), last.ceiling_state.copy()
    else:
        image = np.empty((nc, nc, 3), np.uint8)
        image[:] = prior_rgb(store, Surface.CEILING)
        states = np.zeros((nc, nc), np.uint8)
    _paste(image, states, rgb, obs, out)
    return image, states


def _inferred(image: np.ndarray, state: np.ndarray, prior, device: torch.device,
              kinds: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`infer_unseen` of a texture whose rows run opposite to its state's (row 0 at max y, state row v along
    +y; ``prior`` and ``kinds`` as the image); the state returned as given."""
    shown, st = infer_unseen(image, state[::-1], prior, device, kinds)
    return shown, np.ascontiguousarray(st[::-1])


def _ceiling_inferred(store: TileStore, baked: BakedTile, band: BandGetter | None, mode: ColourMode,
                      device: torch.device) -> tuple[np.ndarray, np.ndarray]:
    """The ceiling's image and state with its unseen texels inferred from its seen ones and, with ``band``, its
    neighbours' within the seam radius of its border."""
    prior = prior_rgb(store, Surface.CEILING)
    if band is None:
        return _inferred(baked.ceiling, baked.ceiling_state, prior, device)
    nc, r = baked.ceiling_state.shape[0], seam_radius(SeamParams(), store.geometry.ceiling_texel_m)
    under = np.empty((nc + 2 * r, nc + 2 * r, 3), np.uint8)
    under[:] = prior
    grid = GridSums(store, baked.tile, nc, device, band, mode)
    image, state = _bordered(grid, baked.ceiling, baked.ceiling_state, under, r)
    shown, st = _inferred(image, state, prior, device)
    inner = slice(r, r + nc)
    return np.ascontiguousarray(shown[inner, inner]), np.ascontiguousarray(st[inner, inner])


def _strips(rgb: np.ndarray, state: np.ndarray, rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Wall samples (M, 3) uint8 and (M,) uint8 in segment, column, row order as the strips laid end to end:
    (rows, M / rows, 3) and (rows, M / rows), row 0 at the foot of the walls."""
    return rgb.reshape(-1, rows, 3).transpose(1, 0, 2), np.ascontiguousarray(state.reshape(-1, rows).T)


def _walls_inferred(store: TileStore, baked: BakedTile, band: WallGetter | None, mode: ColourMode,
                    device: torch.device) -> tuple[np.ndarray, np.ndarray]:
    """The wall samples' colours (M, 3) uint8 and states (M,) uint8 with the unseen ones inferred along the walls:
    the strips end to end in segment order (a wall's segments follow each other), each row from the seen texels at
    its height, and, where a strip runs on into a neighbour's (``band`` reads its sums), from the continuing wall's
    within :data:`~parkingtwin.tiles.wall_halo.INFER_REACH_M` of the border."""
    samples = store.samples(baked.tile)
    rgb, state, own = baked.wall_rgb, baked.wall_state, None
    if band is not None:  # (a tile no wall of which runs on: its own samples, in their order)
        _, rgb, state, own = bordered_walls(store, baked.tile, rgb, state, band, mode, infer_columns(store))
    image, st = infer_unseen(*_strips(rgb, state, samples.wall_rows), prior_rgb(store, Surface.WALL), device,
                             along_rows=True)
    rgb, state = image.transpose(1, 0, 2).reshape(-1, 3), st.T.reshape(-1)
    return (rgb, state) if own is None else (rgb[own], state[own])


def infer_parts(store: TileStore, baked: BakedTile, parts: Iterable[Surface], device: torch.device | str = "cpu",
                band: BandGetter | None = None, mode: ColourMode = ColourMode.C, ceiling_band: BandGetter | None = None,
                wall_band: WallGetter | None = None) -> BakedTile:
    """The bake with the never-seen texels of ``parts`` (Surface.FLOOR, WALL, CEILING) inferred again from the seen
    texels of the same surface (:func:`parkingtwin.inpaint.infer_unseen`) and from the neighbours' near the border
    (floor and ceiling: within the seam radius; walls: within :data:`~parkingtwin.tiles.wall_halo.INFER_REACH_M` of
    a linked end; their sums read by ``band``, ``ceiling_band`` and ``wall_band``, resolved as ``mode``; None: the
    tile's alone): a bake made with ``infer`` false, or one whose parts changed since, becomes the whole bake's
    colours."""
    parts, dev = set(parts), torch.device(device)
    out = replace(baked)
    if Surface.FLOOR in parts:
        out.floor, out.floor_state = _floor_inferred(store, baked, band, mode, dev)
    if Surface.WALL in parts and len(baked.wall_uv):
        out.wall_rgb, out.wall_state = _walls_inferred(store, baked, wall_band, mode, dev)
        out.atlas, out.atlas_state, _ = wall_atlas(store.samples(baked.tile), out.wall_rgb, out.wall_state,
                                                   prior=prior_rgb(store, Surface.WALL))
    if Surface.CEILING in parts and baked.ceiling is not None:
        out.ceiling, out.ceiling_state = _ceiling_inferred(store, baked, ceiling_band, mode, dev)
    return out


@dataclass(frozen=True)
class Halo:
    """Where a bake reads the sums around its tile, per surface: ``bands[Surface.FLOOR]`` and
    ``bands[Surface.CEILING]`` (a :data:`BandGetter`: ``(tile, ys, xs) -> (C, h, w)``), ``bands[Surface.WALL]`` (a
    ``WallGetter``: ``(tile, span) -> (C, m)``); a surface not given reads the neighbours' committed states from the
    store. ``own``: the tile's own floor sums (default: the state's)."""

    bands: dict[Surface, Callable] = field(default_factory=dict)
    own: BandGetter | None = None


@dataclass(frozen=True)
class BakeOptions:
    """How a tile is baked: the colour ``mode``, the ``seams`` filter (None: none), ``infer`` the unseen texels (false:
    they keep the previous bake's inference, else the prior, until :func:`infer_parts`), and the GLB's ``texture``
    codec (png or jpeg)."""

    mode: ColourMode = ColourMode.C
    seams: SeamParams | None = SeamParams()
    infer: bool = True
    texture: str = "png"


def _getters(store: TileStore, tile: TileId, state: TileState, halo: Halo) -> tuple[BandGetter, BandGetter,
                                                                                    WallGetter]:
    """The readers of the floor's, the ceiling's and the walls' sums of the tile (its ``state``, or ``halo.own`` for
    the floor) and of its neighbours (``halo.bands``; default: their committed states in the store)."""
    n, nc, dev = store.floor_n, math.isqrt(state.ceiling.shape[1]), state.floor.device
    b = halo.bands
    theirs = b.get(Surface.FLOOR) or (lambda t, ys, xs: store.load_band(t, ys, xs, dev))
    mine = halo.own or (lambda t, ys, xs: state.floor.reshape(-1, n, n)[:, ys, xs])
    ceilings = b.get(Surface.CEILING) or (lambda t, ys, xs: store.load_band(t, ys, xs, dev, Surface.CEILING))
    walls = b.get(Surface.WALL) or (lambda t, span: store.load_band(t, span, slice(None), dev, Surface.WALL))
    floor = lambda t, ys, xs: mine(t, ys, xs) if t == tile else theirs(t, ys, xs)  # noqa: E731
    ceiling = lambda t, ys, xs: (state.ceiling.reshape(-1, nc, nc)[:, ys, xs] if t == tile  # noqa: E731
                                 else ceilings(t, ys, xs))
    wall = lambda t, span: state.wall[:, span] if t == tile else walls(t, span)  # noqa: E731
    return floor, ceiling, wall


def changed_parts(changed: Changes | None) -> set[Surface]:
    """The textured parts a bake with these changes resolves again (None: a whole bake, all of them)."""
    if changed is None:
        return {Surface.FLOOR, Surface.WALL, Surface.CEILING}
    return {s for s, c in ((Surface.FLOOR, changed.floor), (Surface.WALL, changed.wall),
                           (Surface.CEILING, changed.ceiling)) if c is not None}


def bake_tile(store: TileStore, tile: TileId, state: TileState, halo: Halo = Halo(),
              options: BakeOptions = BakeOptions(), previous: BakedTile | None = None, changed: Changes | None = None,
              stamp: tuple[int, int] | None = None) -> BakedTile:
    """Colours of one tile, as ``options`` say. ``halo`` reads the neighbours' sums for the seams (default: the bands
    of their committed states, read from the store). With the tile's ``previous`` bake and what ``changed`` since
    (:meth:`TileState.take_changed`), only the floor and the ceiling around their change and the wall columns around
    theirs are resolved and smoothed again (the same colours as a whole bake, where the sums are the same); the unseen
    texels of a changed part are inferred again from its seen ones (unless ``options.infer`` is false).
    ``stamp``: the (version, frames) the bake is of (default: the state's)."""
    mode, seams, infer = options.mode, options.seams, options.infer
    get, get_ceiling, get_wall = _getters(store, tile, state, halo)
    samples = store.samples(tile)
    last = previous if changed is not None else None
    image, floor_state, prior, halo = _floor_image(store, tile, state, get, mode, seams, last,
                                                   changed.floor if last else None)
    atlas, atlas_state, uv = _walls(store, state, samples, mode, last, changed.wall if last else None, seams,
                                    get_wall)
    ay, ax = _layout(samples)[:2] if len(samples.wall_columns) else (np.zeros(0, np.intp),) * 2
    ceiling, ceiling_state = None, None
    nc = samples.ceiling_mask.shape[0]
    if nc:
        ceiling, ceiling_state = _ceiling(store, state, nc, mode, last, changed.ceiling if last else None, seams,
                                          get_ceiling)
    version, frames = stamp or (state.version, state.frames)
    wall_state = atlas_state[ay, ax]
    baked = BakedTile(tile, version, frames, image, atlas, uv, int((floor_state == TexelState.OBSERVED).sum()),
                      int((wall_state == TexelState.OBSERVED).sum()), floor_state, atlas[ay, ax], wall_state,
                      atlas_state, prior, halo, ceiling, ceiling_state)
    if not infer:
        return baked
    # a part unchanged since the last bake is that bake's, its inferred texels included: not inferred again
    todo = changed_parts(changed if last is not None else None)
    if seams is None:
        todo.add(Surface.FLOOR)  # (an unsmoothed bake's floor is always whole)
    return infer_parts(store, baked, todo, state.floor.device, get, mode, get_ceiling, get_wall)


def baked_scene(store: TileStore, baked: BakedTile, texture: str = "png") -> list:
    """The tile as trimesh parts (z-up) with its floor texture, wall atlas and ceiling texture (written as
    ``texture``: png or jpeg)."""
    mesh: TileMesh = store.mesh(baked.tile)
    images = {Surface.FLOOR: baked.floor, Surface.WALL: baked.atlas, Surface.CEILING: baked.ceiling}
    return tile_scene(mesh, store.grid.bounds(baked.tile), tile_key(baked.tile), images, baked.wall_uv, texture,
                      texel_states(baked))


def texel_states(baked: BakedTile) -> dict[Surface, np.ndarray]:
    """Each textured surface's (H, W) uint8 TexelState, texel for texel as its texture (row 0 at max y)."""
    out = {Surface.FLOOR: baked.floor_state[::-1], Surface.WALL: baked.atlas_state}
    if baked.ceiling_state is not None:
        out[Surface.CEILING] = baked.ceiling_state[::-1]
    return out

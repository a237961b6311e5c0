"""Bake: accumulators to colours, seams smoothed with a one-tile halo, and a tile GLB stamped with its version.

The floor becomes a texture at the sample resolution (one texel per floor sample), the walls a texture atlas with one
strip per wall segment (shelf-packed, each strip padded by its edge samples), the ceiling a texture as the floor's. A
texel shows its observed tier of fused colour (the paper's), else its fallback tier (grazing views,
:mod:`parkingtwin.fusion`); a texel neither saw takes a colour inferred from the seen texels of its texture
(:mod:`parkingtwin.inpaint`) over the prior: the map's drawing (floor) or a neutral colour (walls, ceiling); a
texture nothing saw shows the prior. Each texel's :class:`TexelState` is kept beside the colours. Seams of the
observed tier are smoothed, and unseen texels inferred, across tile borders: the floor and the ceiling with a ring of
the neighbours' texels, a wall strip the border cuts with the strip it runs on into (:mod:`parkingtwin.tiles.halo`).
An incremental bake resolves the floor and the ceiling around their change, and the walls in the columns around
theirs. The walls are inferred along the walls (the strips end to end, row by row), not across the atlas, whose
packing puts unrelated strips side by side.

:func:`bake_tile` reads what the bake needs once, up front: the static twin's part
(:class:`~parkingtwin.tiles.halo.BakeStatics`) and the neighbours' sums (:class:`~parkingtwin.tiles.halo.Halo`, as
far as :func:`bake_reach` says); :func:`bake` itself is a function of the tile's state and those, reads no store, and
gives a :class:`Texture` per :class:`Surface`.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace

import numpy as np
import torch

from parkingtwin.color import srgb_times
from parkingtwin.fusion import ColourMode, resolve_tiers
from parkingtwin.geometry import Surface, TileMesh, TileSamples
from parkingtwin.inpaint import infer_unseen
from parkingtwin.seams import SeamParams, seam_mask, seam_radius, seam_smooth
from parkingtwin.texels import TexelState

from .export import SURFACE_RGB, tile_scene
from .grid import TileId, tile_key
from .halo import (
    FROM_STORE,
    BakeStatics,
    FloorPrior,
    Halo,
    HaloSources,
    Reach,
    Ring,
    WallEnd,
    Window,
    read_halo,
    read_statics,
    ring_span,
    ring_spans,
    wall_windows,
    window_samples,
)
from .shown_exposure import shown_gain
from .state import Changes, Rect, TileState
from .store import TileStore

__all__ = ["BakeOptions", "BakedTile", "Texture", "bake_reach", "bake", "atlas_layout", "sample_places", "strip_pads",
           "wall_atlas", "bordered_walls", "bake_tile", "infer_parts", "changed_parts", "baked_scene",
           "neighbour_reach", "texel_states"]

TEXTURED = (Surface.FLOOR, Surface.WALL, Surface.CEILING)


@dataclass(frozen=True)
class Texture:
    """One surface's baked texture: ``image`` (H, W, 3) uint8 as the GLB shows it (floor and ceiling: row 0 at the
    tile's max y) and ``state`` (H, W) uint8 each texel's :class:`TexelState` (floor and ceiling: row v along +y, the
    image's rows reversed; the wall atlas: as the atlas)."""

    image: np.ndarray
    state: np.ndarray

    def copy(self) -> Texture:
        return Texture(self.image.copy(), self.state.copy())

    @property
    def observed(self) -> np.ndarray:
        """(H, W) bool the observed tier's texels, as ``state``."""
        return self.state == TexelState.OBSERVED


@dataclass
class BakedTile:
    """A tile's bake: ``textures`` per surface (floor and walls always, the ceiling where the tile has one);
    ``wall_uv`` (4 W, 2) the texture coordinates of the wall vertices (corners a0, b0, bH, aH of each segment, OpenGL
    v up); ``wall_rgb`` (M, 3) uint8 and ``wall_state`` (M,) uint8 the wall samples as the atlas shows them;
    ``drawing`` the map's drawing of the floor (shared by a tile's bakes); ``shown`` the gain its colours are shown
    at (:mod:`parkingtwin.tiles.shown_exposure`)."""

    tile: TileId
    version: int
    frames: int
    textures: dict[Surface, Texture]
    wall_uv: np.ndarray
    wall_rgb: np.ndarray
    wall_state: np.ndarray
    drawing: FloorPrior
    shown: float = 1.0

    def observed(self, surface: Surface) -> int:
        """How many texels (walls: samples) of ``surface`` show its observed tier."""
        if surface == Surface.WALL:
            return int((self.wall_state == TexelState.OBSERVED).sum())
        texture = self.textures.get(surface)
        return 0 if texture is None else int(texture.observed.sum())


@dataclass(frozen=True)
class BakeOptions:
    """How a tile is baked: the colour ``mode``, the ``seams`` filter (None: none), ``infer`` the unseen texels (false:
    they keep the previous bake's inference, else the prior, until :func:`infer_parts`), and the GLB's ``texture``
    codec (png or jpeg)."""

    mode: ColourMode = ColourMode.C
    seams: SeamParams | None = SeamParams()
    infer: bool = True
    texture: str = "png"


@dataclass(frozen=True)
class GridSums:
    """A tile's (n, n) texel grid (its floor or its ceiling) and its sums: ``own(ys, xs)`` the tile's (C, h, w),
    ``ring`` its neighbours' (None: none read), resolved in colour ``mode`` on ``device`` and shown ``shown`` times
    brighter (:mod:`parkingtwin.tiles.shown_exposure`)."""

    n: int
    own: Callable[[slice, slice], torch.Tensor]
    ring: Ring | None
    mode: ColourMode
    device: torch.device
    shown: float = 1.0


def _resolve(sums: torch.Tensor, mode: ColourMode, shown: float) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`~parkingtwin.fusion.resolve_tiers` of ``sums`` (C, K), the colours shown ``shown`` times brighter."""
    rgb, state = resolve_tiers(sums, mode)
    return srgb_times(rgb, shown), state


def _halo_grid(g: GridSums, r: int, window: Rect | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The colours of the grid padded by ``r`` texels taken from its neighbours' states: (h, w, 3) sRGB and (h, w)
    uint8 :class:`TexelState` (OBSERVED, FALLBACK or PRIOR) over ``window`` (rows y0, y1 and columns x0, x1 of the
    padded (n + 2r)^2 grid; default all of it)."""
    n = g.n
    y0, y1, x0, x1 = window or (0, n + 2 * r, 0, n + 2 * r)
    rgb = torch.zeros((y1 - y0, x1 - x0, 3), device=g.device)
    obs = torch.zeros((y1 - y0, x1 - x0), dtype=torch.uint8, device=g.device)
    spans = ring_spans(n, r)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            # rows run along +y (j), columns along +x (i); of a neighbour only the band nearest this tile is resolved
            rows, cols = ring_span(*spans[dj], (y0, y1)), ring_span(*spans[di], (x0, x1))
            if rows is None or cols is None:
                continue
            (ys, ty), (xs, tx) = rows, cols
            if di == dj == 0:
                acc = g.own(ys, xs)
            else:
                acc = g.ring.read((di, dj), ys, xs) if g.ring is not None else None
                if acc is None:  # (no such neighbour)
                    continue
            c, o = _resolve(acc.reshape(acc.shape[0], -1).to(rgb.device), g.mode, g.shown)
            h, w = acc.shape[1], acc.shape[2]
            rgb[ty, tx], obs[ty, tx] = c.reshape(h, w, 3), o.reshape(h, w)
    return rgb, obs


def _smoothing_window(n: int, r: int, rect: Rect) -> tuple[Rect, Rect]:
    """The window of the padded grid a change of ``rect`` reads to resolve and smooth again the texels it can reach
    (within r of it), and those texels (``out``, tile texels)."""
    v0, v1, u0, u1 = rect
    m = 2 * r + 1  # what a texel within r of the change reads: colours within r, variances within 1 more
    window = (max(v0 + r - m, 0), min(v1 + r + m, n + 2 * r), max(u0 + r - m, 0), min(u1 + r + m, n + 2 * r))
    return window, (max(v0 - r, 0), min(v1 + r, n), max(u0 - r, 0), min(u1 + r, n))


def _changed_window(g: GridSums, texel: float, seams: SeamParams, rect: Rect) -> tuple[torch.Tensor, torch.Tensor,
                                                                                       Rect]:
    """The grid's colours ((h, w, 3) sRGB) and states ((h, w) uint8) over ``out``, the texels a change of ``rect``
    can reach, resolved and smoothed as over the whole grid (exact at least 2r + 1 texels inside the window's edges
    where they are not the grid's); and ``out``."""
    n, r = g.n, seam_radius(seams, texel)
    window, out = _smoothing_window(n, r, rect)
    rgb, state = _halo_grid(g, r, window)
    valid = state == TexelState.OBSERVED  # the fallback tier is shown as fused: neither smoothed nor a neighbour
    mask = seam_mask(rgb, valid, seams)
    y0, y1, x0, x1 = window  # the halo's texels are not smoothed: they are the neighbours'
    mask[: max(r - y0, 0)] = False
    mask[max(n + r - y0, 0):] = False
    mask[:, : max(r - x0, 0)] = False
    mask[:, max(n + r - x0, 0):] = False
    keep = torch.zeros_like(mask)  # what is read of the result: smoothing elsewhere would be thrown away
    keep[out[0] + r - y0:out[1] + r - y0, out[2] + r - x0:out[3] + r - x0] = True
    rgb = seam_smooth(rgb, valid, texel, seams, mask & keep)
    ys = slice(out[0] + r - y0, out[1] + r - y0)
    xs = slice(out[2] + r - x0, out[3] + r - x0)
    return rgb[ys, xs], state[ys, xs], out


def _paste(texture: Texture, rgb: torch.Tensor, obs: torch.Tensor, out: Rect) -> None:
    """Write the seen texels of ``out`` (``rgb`` (h, w, 3) sRGB, ``obs`` (h, w) uint8 state, rows along +v) into a
    floor or ceiling ``texture``; the unseen keep what they show (the prior, or the last inference)."""
    n = texture.state.shape[0]
    fused, o = _bytes(rgb), obs.cpu().numpy()
    v0, v1, u0, u1 = out
    seen = o != TexelState.PRIOR
    rows = texture.image[n - v1:n - v0][::-1, u0:u1]  # a view: image row n - 1 - v holds texel row v
    rows[seen] = fused[seen]
    texture.state[v0:v1, u0:u1] = np.where(seen, o, texture.state[v0:v1, u0:u1])


def _grid(statics: BakeStatics, surface: Surface, state: TileState, own, halo: Halo, mode: ColourMode) -> GridSums:
    """The floor's or the ceiling's :class:`GridSums` of this bake (``own``: the tile's floor reader, or None)."""
    if surface == Surface.FLOOR:
        n, sums = statics.n, state.floor
        read = own or (lambda ys, xs: sums.reshape(-1, n, n)[:, ys, xs])
    else:
        n, sums = statics.nc, state.ceiling
        read = lambda ys, xs: sums.reshape(-1, n, n)[:, ys, xs]  # noqa: E731
    return GridSums(n, read, halo.rings.get(surface), mode, sums.device, statics.shown)


def _grid_image(statics: BakeStatics, g: GridSums, surface: Surface, seams: SeamParams | None,
                start: Texture, rect: Rect | None, sums: torch.Tensor) -> Texture:
    """The floor's or the ceiling's texture: ``start`` (the last bake's, or the prior) with the seen colours pasted
    over it, whole or (``rect``) around a change; ``sums`` the tile's (C, n^2) (resolved whole without ``seams``)."""
    n = g.n
    if seams is None:
        rgb, obs = _resolve(sums, g.mode, g.shown)
        rgb, obs, out = rgb.reshape(n, n, 3), obs.reshape(n, n), (0, n, 0, n)
    else:
        rgb, obs, out = _changed_window(g, statics.texels[surface], seams, rect or (0, n, 0, n))
    _paste(start, rgb, obs, out)
    return start


def _floor(statics: BakeStatics, g: GridSums, sums: torch.Tensor, seams: SeamParams | None,
           previous: BakedTile | None, rect: Rect | None) -> tuple[Texture, FloorPrior]:
    """The floor's seen colours over its prior (unseen texels PRIOR, or INFERRED with the previous bake's inferred
    colour) and its drawing: in full, or (given the tile's ``previous`` bake and the floor texels ``rect`` changed
    since; None: none) only around them."""
    incremental = previous is not None and seams is not None
    if incremental:
        start, drawing = previous.textures[Surface.FLOOR].copy(), previous.drawing
        if rect is None:
            return start, drawing
    else:
        drawing = statics.drawing
        start = Texture(drawing.inner.copy(), np.zeros((g.n, g.n), np.uint8))
    return _grid_image(statics, g, Surface.FLOOR, seams, start, rect if incremental else None, sums), drawing


def _ceiling(statics: BakeStatics, g: GridSums, sums: torch.Tensor, seams: SeamParams | None,
             previous: BakedTile | None, rect: Rect | None) -> Texture:
    """The ceiling's texture of seen colours (unseen texels the ``previous`` bake's inference or the prior), as the
    floor: given the ``previous`` bake, only around the texels ``rect`` changed since (None: none); else whole."""
    last = previous.textures.get(Surface.CEILING) if previous is not None else None
    if last is not None and rect is None:
        return last.copy()
    if last is not None:  # the unseen keep the last bake's colour: the prior or its inference
        start = last.copy()
    else:
        image = np.empty((g.n, g.n, 3), np.uint8)
        image[:] = statics.priors[Surface.CEILING]
        start = Texture(image, np.zeros((g.n, g.n), np.uint8))
    return _grid_image(statics, g, Surface.CEILING, seams, start, rect if last is not None else None, sums)


def _bordered(g: GridSums, texture: Texture, under: np.ndarray, r: int) -> tuple[np.ndarray, np.ndarray]:
    """A bake's (n, n) texture of the grid bordered by ``r`` texels of its neighbours' fused colours and states (as
    fused: their seams are not smoothed), ``under`` ((n + 2r, n + 2r, 3) uint8) where they saw nothing (their state
    PRIOR): (P, P, 3) uint8 row 0 at max y, (P, P) uint8 row v along +y."""
    n = g.n
    P = n + 2 * r
    out, st = under.copy(), np.zeros((P, P), np.uint8)
    out[r:r + n, r:r + n], st[r:r + n, r:r + n] = texture.image, texture.state
    for y0, y1, x0, x1 in ((0, r, 0, P), (r + n, P, 0, P), (r, r + n, 0, r), (r, r + n, r + n, P)):
        rgb, ring = _halo_grid(g, r, (y0, y1, x0, x1))
        st[y0:y1, x0:x1] = ring.cpu().numpy()
        out[P - y1:P - y0, x0:x1] = _bytes(rgb)[::-1]  # image row P - 1 - v holds texel row v
    return out, st


def _inferred(image: np.ndarray, state: np.ndarray, prior, device: torch.device,
              kinds: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`infer_unseen` of a texture whose rows run opposite to its state's (row 0 at max y, state row v along
    +y; ``prior`` and ``kinds`` as the image); the state returned as given."""
    shown, st = infer_unseen(image, state[::-1], prior, device, kinds)
    return shown, np.ascontiguousarray(st[::-1])


def _floor_inferred(baked: BakedTile, g: GridSums | None, device: torch.device) -> Texture:
    """The floor with its unseen texels inferred from its seen ones and, with ``g``'s ring, its neighbours' within
    the border (so that an unseen stretch cut by a tile border takes one colour across it)."""
    floor, drawing = baked.textures[Surface.FLOOR], baked.drawing
    n = floor.state.shape[0]
    r = drawing.r if g is not None else 0
    image, state = _bordered(g, floor, drawing.image, r) if r else (floor.image, floor.state)
    c = slice(drawing.r - r, drawing.r + n + r)
    shown, st = _inferred(image, state, drawing.image[c, c], device, drawing.kinds[c, c])
    inner = slice(r, r + n)
    return Texture(np.ascontiguousarray(shown[inner, inner]), np.ascontiguousarray(st[inner, inner]))


def _ceiling_inferred(statics: BakeStatics, baked: BakedTile, g: GridSums | None, device: torch.device) -> Texture:
    """The ceiling with its unseen texels inferred from its seen ones and, with ``g``'s ring, its neighbours' within
    the seam radius of its border."""
    prior, ceiling = statics.priors[Surface.CEILING], baked.textures[Surface.CEILING]
    if g is None:
        return Texture(*_inferred(ceiling.image, ceiling.state, prior, device))
    nc, r = ceiling.state.shape[0], seam_radius(SeamParams(), statics.texels[Surface.CEILING])
    under = np.empty((nc + 2 * r, nc + 2 * r, 3), np.uint8)
    under[:] = prior
    image, state = _bordered(g, ceiling, under, r)
    shown, st = _inferred(image, state, prior, device)
    inner = slice(r, r + nc)
    return Texture(np.ascontiguousarray(shown[inner, inner]), np.ascontiguousarray(st[inner, inner]))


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


def atlas_layout(columns: np.ndarray, rows: int, pad: int = 1) -> tuple[np.ndarray, np.ndarray, tuple[int, int],
                                                                      np.ndarray]:
    """The shelf packing of strips of ``columns`` (W,) int64 and ``rows``, ``pad`` texels apart: each sample's atlas
    rows and columns (M,), the atlas shape and the uv (4 W, 2) of the strips' corners."""
    return _atlas_layout(np.ascontiguousarray(columns, np.int64).tobytes(), int(rows), pad)


def sample_places(samples: TileSamples, pad: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Where a tile's wall samples are in its atlas: rows and columns (M,) ((0,): it has no walls)."""
    if not len(samples.wall_columns):
        return np.zeros(0, np.intp), np.zeros(0, np.intp)
    return atlas_layout(samples.wall_columns, samples.wall_rows, pad)[:2]


def strip_pads(samples: TileSamples, pad: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The atlas rows and columns of a tile's strips' pads and the sample each repeats."""
    return _pads(np.ascontiguousarray(samples.wall_columns, np.int64).tobytes(), int(samples.wall_rows), pad)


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
    ay, ax, shape, uv = atlas_layout(samples.wall_columns, samples.wall_rows, pad)
    atlas = np.empty((*shape, 3), np.uint8)
    atlas[:] = prior
    atlas_state = np.zeros(shape, np.uint8)
    shown = np.where(state[:, None] != TexelState.PRIOR, rgb, prior)
    atlas[ay, ax], atlas_state[ay, ax] = shown, state
    py, px, source = strip_pads(samples, pad)
    atlas[py, px], atlas_state[py, px] = shown[source], state[source]
    return atlas, atlas_state, uv.copy()


def _bytes(rgb: torch.Tensor) -> np.ndarray:
    """sRGB in [0, 1] as uint8."""
    return (rgb.clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()


def _carry_inferred(atlas: Texture, previous: Texture | None) -> Texture:
    """A wall atlas resolved again with the ``previous`` bake's inferred colour where a texel is still unseen: a bake
    that leaves the inference for later (the live bake) shows the last inference there meanwhile, not the prior."""
    if previous is None or previous.state.shape != atlas.state.shape:
        return atlas
    keep = (atlas.state == TexelState.PRIOR) & (previous.state == TexelState.INFERRED)
    return Texture(np.where(keep[..., None], previous.image, atlas.image), np.where(keep, previous.state, atlas.state))


def bordered_walls(samples: TileSamples, rgb: np.ndarray, state: np.ndarray, ends: Iterable[WallEnd],
                   mode: ColourMode, r: int, windows: list[Window] | None = None,
                   shown: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The tile's wall samples (of ``windows``, default every segment whole) with, at each end of a segment that
    runs on into a neighbour's (where the window reaches it), up to ``r`` columns of the continuing wall's fused
    colours (``ends``: its sums, at least ``r`` columns of them where it has them; resolved as ``mode``).

    Args:
        rgb: (M, 3) uint8 the windows' wall sample colours, state: (M,) uint8 their TexelState (window, column, row).

    Returns:
        the widened windows' columns (W,) int64, their samples' colours (Mw, 3) uint8 and states (Mw,) uint8 (in the
        same order), and (M,) int64 where each of the windows' samples is among them.
    """
    every = np.asarray(samples.wall_columns, np.int64)
    windows = windows if windows is not None else [(k, 0, int(c)) for k, c in enumerate(every)]
    cols, rows = np.array([c1 - c0 for _, c0, c1 in windows], np.int64), samples.wall_rows
    lead, trail, pieces = np.zeros_like(cols), np.zeros_like(cols), []
    at_start = {k: j for j, (k, c0, _) in enumerate(windows) if c0 == 0}  # a segment's window with its first column
    at_stop = {k: j for j, (k, _, c1) in enumerate(windows) if c1 == every[k]}  # and its last
    for end in ends:
        link = end.link
        j = (at_stop if link.at_end else at_start).get(link.segment)
        if j is None:
            continue
        k = min(r, end.columns)  # their first columns follow my end, their last lead my start
        sums = end.sums[:, :k * rows] if link.at_end else end.sums[:, end.sums.shape[1] - k * rows:]
        (trail if link.at_end else lead)[j] = k
        pieces.append((link, j, sums, k))
    wide = cols + lead + trail
    wstart = (np.cumsum(wide) - wide) * rows
    seg = np.repeat(np.arange(len(cols)), cols * rows)
    own = wstart[seg] + lead[seg] * rows + np.arange(len(seg)) - ((np.cumsum(cols) - cols) * rows)[seg]
    out_rgb = np.zeros((int(wide.sum()) * rows, 3), np.uint8)
    out_state = np.zeros(len(out_rgb), np.uint8)
    out_rgb[own], out_state[own] = rgb, state
    for link, j, sums, k in pieces:
        c, o = _resolve(sums, mode, shown)
        at = int(wstart[j]) + (int(lead[j] + cols[j]) if link.at_end else 0) * rows
        out_rgb[at:at + k * rows] = _bytes(c)
        out_state[at:at + k * rows] = o.cpu().numpy()
    return wide, out_rgb, out_state, own


def _wall_grid(samples: TileSamples, rgb: np.ndarray, state: np.ndarray, halo: Halo, mode: ColourMode, r: int,
               windows: list[Window] | None = None,
               shown: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The wall strips of ``windows`` (default every segment whole) on one grid, ``r`` texels apart (a filter of
    radius ``r`` reads one strip alone), each widened by up to ``r`` columns of the walls it runs on into
    (:func:`bordered_walls`; ``rgb`` (M, 3) uint8 and ``state`` (M,) uint8 the windows'
    samples): (Hg, Wg, 3) uint8, (Hg, Wg) uint8 state (PRIOR between the strips), and the rows and columns (M,) of
    the windows' samples in it."""
    wide, wrgb, wstate, own = bordered_walls(samples, rgb, state, halo.walls, mode, r, windows, shown)
    ay, ax, shape, _ = atlas_layout(wide, samples.wall_rows, r)
    grid = np.zeros((*shape, 3), np.uint8)
    grid_state = np.zeros(shape, np.uint8)
    grid[ay, ax], grid_state[ay, ax] = wrgb, wstate
    return grid, grid_state, ay[own], ax[own]


def _walls_smoothed(statics: BakeStatics, halo: Halo, rgb: np.ndarray, state: np.ndarray, options: BakeOptions,
                    device: torch.device, windows: list[Window] | None = None) -> np.ndarray:
    """(M, 3) uint8 the colours of the wall samples of ``windows`` (default every segment whole; ``rgb`` (M, 3)
    uint8, ``state`` (M,) uint8) with their seams smoothed within each strip and, where a strip runs on into a
    neighbour's, across the border."""
    seams, texel = options.seams, statics.texels[Surface.WALL]
    r = seam_radius(seams, texel)
    grid, grid_state, oy, ox = _wall_grid(statics.samples, rgb, state, halo, options.mode, r, windows, statics.shown)
    colours = torch.from_numpy(grid).to(device).float() / 255
    valid = torch.from_numpy(grid_state).to(device) == TexelState.OBSERVED
    mask = seam_mask(colours, valid, seams)
    keep = torch.zeros_like(mask)  # the continuing walls' columns are the neighbours': read, not smoothed
    keep[torch.as_tensor(oy, device=device), torch.as_tensor(ox, device=device)] = True
    return _bytes(seam_smooth(colours, valid, texel, seams, mask & keep))[oy, ox]


def _walls(statics: BakeStatics, sums: torch.Tensor, halo: Halo, options: BakeOptions, previous: BakedTile | None,
           span: tuple[int, int] | None) -> tuple[Texture, np.ndarray]:
    """The wall atlas of seen colours (seams smoothed within each strip and across borders into the walls they run
    on into; unseen texels the ``previous`` bake's inference or the prior) and its uv; ``sums`` (C, M) the tile's.
    Given the ``previous`` bake, only the columns within the seam radius of the samples ``span`` changed since are
    resolved again (None: none, the previous bake's walls), as the floor around its change; else whole."""
    samples, seams = statics.samples, options.seams
    if previous is not None and span is None:
        return previous.textures[Surface.WALL].copy(), previous.wall_uv
    if previous is None or seams is None or not len(samples.wall_columns):
        return _walls_whole(statics, sums, halo, options, previous)
    r = seam_radius(seams, statics.texels[Surface.WALL])
    windows = wall_windows(samples, span, 2 * r + 1)  # what a column within r of the change reads, as the floor's
    idx = window_samples(samples, windows)
    wrgb, wstate = _resolve(sums[:, torch.as_tensor(idx, device=sums.device)], options.mode, statics.shown)
    rgb, st = _bytes(wrgb), wstate.cpu().numpy()
    rgb = _walls_smoothed(statics, halo, rgb, st, options, sums.device, windows)
    reach = window_samples(samples, wall_windows(samples, span, r))  # the columns the change can reach
    shown = np.zeros(sums.shape[1], bool)
    shown[reach] = True
    take = shown[idx] & (st != TexelState.PRIOR)  # the unseen keep the last bake's colour: the prior or its inference
    atlas = previous.textures[Surface.WALL].copy()
    ay, ax = sample_places(samples)
    atlas.image[ay[idx[take]], ax[idx[take]]], atlas.state[ay[idx[take]], ax[idx[take]]] = rgb[take], st[take]
    py, px, source = strip_pads(samples)
    pad = shown[source]  # the strips' pads repeat their edge samples
    atlas.image[py[pad], px[pad]] = atlas.image[ay[source[pad]], ax[source[pad]]]
    atlas.state[py[pad], px[pad]] = atlas.state[ay[source[pad]], ax[source[pad]]]
    return atlas, previous.wall_uv


def _walls_whole(statics: BakeStatics, sums: torch.Tensor, halo: Halo, options: BakeOptions,
                 previous: BakedTile | None) -> tuple[Texture, np.ndarray]:
    """:func:`_walls` of every segment (a tile's walls are a few hundred thousand samples at most)."""
    samples = statics.samples
    wrgb, wstate = _resolve(sums, options.mode, statics.shown)
    rgb, st = _bytes(wrgb), wstate.cpu().numpy()
    if options.seams is not None and len(samples.wall_columns):
        rgb = _walls_smoothed(statics, halo, rgb, st, options, sums.device)
    image, state, uv = wall_atlas(samples, rgb, st, prior=statics.priors[Surface.WALL])
    last = previous.textures[Surface.WALL] if previous is not None else None
    return _carry_inferred(Texture(image, state), last), uv


def _strips(rgb: np.ndarray, state: np.ndarray, rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Wall samples (M, 3) uint8 and (M,) uint8 in segment, column, row order as the strips laid end to end:
    (rows, M / rows, 3) and (rows, M / rows), row 0 at the foot of the walls."""
    return rgb.reshape(-1, rows, 3).transpose(1, 0, 2), np.ascontiguousarray(state.reshape(-1, rows).T)


def _walls_inferred(statics: BakeStatics, baked: BakedTile, halo: Halo | None, mode: ColourMode,
                    device: torch.device) -> tuple[np.ndarray, np.ndarray]:
    """The wall samples' colours (M, 3) uint8 and states (M,) uint8 with the unseen ones inferred along the walls:
    the strips end to end in segment order (a wall's segments follow each other), each row from the seen texels at
    its height, and, where a strip runs on into a neighbour's (``halo`` holds its sums), from the continuing wall's
    within :data:`~parkingtwin.tiles.halo.INFER_REACH_M` of the border."""
    samples = statics.samples
    rgb, state, own = baked.wall_rgb, baked.wall_state, None
    if halo is not None:  # (a tile no wall of which runs on: its own samples, in their order)
        _, rgb, state, own = bordered_walls(samples, rgb, state, halo.walls, mode, statics.infer_columns,
                                            shown=statics.shown)
    image, st = infer_unseen(*_strips(rgb, state, samples.wall_rows), statics.priors[Surface.WALL], device,
                             along_rows=True)
    rgb, state = image.transpose(1, 0, 2).reshape(-1, 3), st.T.reshape(-1)
    return (rgb, state) if own is None else (rgb[own], state[own])


def _infer(statics: BakeStatics, baked: BakedTile, parts: set[Surface], halo: Halo | None, mode: ColourMode,
           device: torch.device) -> BakedTile:
    """:func:`infer_parts` with the neighbours' sums read (``halo``; None: the tile's alone)."""
    out = replace(baked, textures=dict(baked.textures))

    def grid(surface: Surface, n: int) -> GridSums | None:
        if halo is None:
            return None
        return GridSums(n, lambda ys, xs: None, halo.rings.get(surface), mode, device, statics.shown)

    if Surface.FLOOR in parts:
        out.textures[Surface.FLOOR] = _floor_inferred(baked, grid(Surface.FLOOR, statics.n), device)
    if Surface.WALL in parts and len(baked.wall_uv):
        out.wall_rgb, out.wall_state = _walls_inferred(statics, baked, halo, mode, device)
        image, state, _ = wall_atlas(statics.samples, out.wall_rgb, out.wall_state,
                                     prior=statics.priors[Surface.WALL])
        out.textures[Surface.WALL] = Texture(image, state)
    if Surface.CEILING in parts and Surface.CEILING in baked.textures:
        out.textures[Surface.CEILING] = _ceiling_inferred(statics, baked, grid(Surface.CEILING, statics.nc), device)
    return out


def _whole_ring(n: int, r: int) -> tuple[int, Rect]:
    """A grid's whole ring of radius ``r``: (r, the whole padded grid)."""
    return r, (0, n + 2 * r, 0, n + 2 * r)


def _join(a: tuple[int, Rect] | None, b: tuple[int, Rect] | None, n: int) -> tuple[int, Rect] | None:
    """One ring read for two uses of it (the smoothing's window, the inference's ring): the wider, whole."""
    if a is None or b is None:
        return a or b
    return a if a == b else _whole_ring(n, max(a[0], b[0]))


def _smoothing_reach(statics: BakeStatics, seams: SeamParams | None, last: BakedTile | None,
                     changed: Changes | None) -> Reach:
    """What a bake's seam smoothing reads around the tile: the windows of the floor's and the ceiling's rings around
    their change (whole without a ``last`` bake of the part), the walls' ends of the windows around theirs."""
    if seams is None:
        return Reach()
    grids = {}
    for surface, n in ((Surface.FLOOR, statics.n), (Surface.CEILING, statics.nc)):
        since = last is not None and surface in last.textures
        rect = changed.of(surface) if since else (0, n, 0, n)
        if n and rect is not None:
            r = seam_radius(seams, statics.texels[surface])
            grids[surface] = (r, _smoothing_window(n, r, rect)[0])
    samples = statics.samples
    if not len(samples.wall_columns) or (last is not None and changed.wall is None):
        return Reach(grids)
    r = seam_radius(seams, statics.texels[Surface.WALL])
    return Reach(grids, r, wall_windows(samples, changed.wall, 2 * r + 1) if last is not None else None)


def _infer_reach(statics: BakeStatics, parts: set[Surface], r_floor: int) -> Reach:
    """What an inference of ``parts`` reads around the tile: the floor's whole ring at ``r_floor`` (its drawing's
    border), the ceiling's at the seam radius, the walls' ends to :data:`~parkingtwin.tiles.halo.INFER_REACH_M`."""
    grids = {}
    if Surface.FLOOR in parts and r_floor:
        grids[Surface.FLOOR] = _whole_ring(statics.n, r_floor)
    if Surface.CEILING in parts and statics.nc:
        grids[Surface.CEILING] = _whole_ring(statics.nc, seam_radius(SeamParams(), statics.texels[Surface.CEILING]))
    walls = Surface.WALL in parts and len(statics.samples.wall_columns)
    return Reach(grids, statics.infer_columns if walls else 0)


def bake_reach(statics: BakeStatics, options: BakeOptions, previous: BakedTile | None = None,
               changed: Changes | None = None) -> Reach:
    """How far a bake (:func:`bake_tile`'s arguments) reads around its tile: the windows its seam smoothing reads
    and, where it infers, the inference's rings and wall ends."""
    last = previous if changed is not None else None
    smooth = _smoothing_reach(statics, options.seams, last, changed)
    if not options.infer:
        return smooth
    todo = _todo(last, changed, options.seams)
    drawing = last.drawing if last is not None and options.seams is not None else statics.drawing
    inferred = _infer_reach(statics, todo, drawing.r)
    sizes = {Surface.FLOOR: statics.n, Surface.CEILING: statics.nc}
    grids = {s: g for s, n in sizes.items() if (g := _join(smooth.grids.get(s), inferred.grids.get(s), n))}
    if inferred.wall_columns:
        return Reach(grids, max(smooth.wall_columns, inferred.wall_columns))
    return Reach(grids, smooth.wall_columns, smooth.wall_windows)


def _todo(last: BakedTile | None, changed: Changes | None, seams: SeamParams | None) -> set[Surface]:
    """The parts a bake infers: those it resolves again (a part unchanged since the last bake is that bake's, its
    inferred texels included); an unsmoothed bake's floor is always whole."""
    todo = changed_parts(changed if last is not None else None)
    return todo | {Surface.FLOOR} if seams is None else todo


def bake(statics: BakeStatics, state: TileState, halo: Halo, options: BakeOptions, last: BakedTile | None,
         changed: Changes | None, stamp: tuple[int, int], own: Callable | None = None) -> BakedTile:
    """The bake of one tile from its ``state`` and the sums around it (``halo``): no store is read. ``last``/
    ``changed``: the tile's last bake and what changed since (None: a whole bake); ``stamp`` (version, frames);
    ``own(ys, xs)``: where the tile's floor sums are read (default the state's)."""
    mode, seams = options.mode, options.seams
    since = (lambda s: changed.of(s)) if last is not None else (lambda s: None)  # noqa: E731
    g = _grid(statics, Surface.FLOOR, state, own, halo, mode)
    floor, drawing = _floor(statics, g, state.floor, seams, last, since(Surface.FLOOR))
    atlas, uv = _walls(statics, state.wall, halo, options, last, since(Surface.WALL))
    textures = {Surface.FLOOR: floor, Surface.WALL: atlas}
    if statics.nc:
        g = _grid(statics, Surface.CEILING, state, None, halo, mode)
        textures[Surface.CEILING] = _ceiling(statics, g, state.ceiling, seams, last, since(Surface.CEILING))
    ay, ax = sample_places(statics.samples)
    baked = BakedTile(statics.tile, *stamp, textures, uv, atlas.image[ay, ax], atlas.state[ay, ax], drawing,
                      statics.shown)
    if not options.infer:
        return baked
    return _infer(statics, baked, _todo(last, changed, seams), halo, mode, state.floor.device)


def bake_tile(store: TileStore, tile: TileId, state: TileState, sources: HaloSources = FROM_STORE,
              options: BakeOptions = BakeOptions(), previous: BakedTile | None = None, changed: Changes | None = None,
              stamp: tuple[int, int] | None = None) -> BakedTile:
    """Colours of one tile, as ``options`` say. ``sources`` says where the neighbours' sums for the seams are read
    (default: their committed states, in the store); what the bake reads of them is read once, before it
    (:func:`parkingtwin.tiles.halo.read_halo`, :func:`bake_reach`). With the tile's ``previous`` bake and what
    ``changed`` since (:meth:`TileState.take_changed`), only the floor and the ceiling around their change and the
    wall columns around theirs are resolved and smoothed again (the same colours as a whole bake, where the sums are
    the same); the unseen texels of a changed part are inferred again from its seen ones (unless ``options.infer``
    is false). ``stamp``: the (version, frames) the bake is of (default: the state's). A ``previous`` bake shown at
    another exposure than the store's now (:mod:`parkingtwin.tiles.shown_exposure`) is not built on: a whole bake."""
    if previous is not None and previous.shown != shown_gain(store):
        previous = changed = None
    last = previous if changed is not None else None
    device = state.floor.device
    first = last is None or options.seams is None  # (else the floor's drawing is the last bake's)
    r = seam_radius(options.seams or SeamParams(), store.geometry.floor_texel_m)
    statics = read_statics(store, tile, r if first else None, device)
    halo = read_halo(store, statics, sources, bake_reach(statics, options, previous, changed), device)
    return bake(statics, state, halo, options, last, changed, stamp or (state.version, state.frames), sources.own)


def infer_parts(store: TileStore, baked: BakedTile, parts: Iterable[Surface], sources: HaloSources | None = None,
                mode: ColourMode = ColourMode.C, device: torch.device | str = "cpu") -> BakedTile:
    """The bake with the never-seen texels of ``parts`` (Surface.FLOOR, WALL, CEILING) inferred again from the seen
    texels of the same surface (:func:`parkingtwin.inpaint.infer_unseen`) and from the neighbours' near the border
    (floor and ceiling: within the seam radius; walls: within :data:`~parkingtwin.tiles.halo.INFER_REACH_M` of
    a linked end; read from ``sources``, resolved as ``mode``; None: the tile's alone): a bake made with ``infer``
    false, or one whose parts changed since, becomes the whole bake's colours."""
    parts, dev = set(parts), torch.device(device)
    statics = read_statics(store, baked.tile)
    halo = None
    if sources is not None:
        halo = read_halo(store, statics, sources, _infer_reach(statics, parts, baked.drawing.r), dev)
    return _infer(statics, baked, parts, halo, mode, dev)


def changed_parts(changed: Changes | None) -> set[Surface]:
    """The textured parts a bake with these changes resolves again (None: a whole bake, all of them)."""
    if changed is None:
        return set(TEXTURED)
    return {s for s in TEXTURED if changed.of(s) is not None}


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


def baked_scene(store: TileStore, baked: BakedTile, texture: str = "png") -> list:
    """The tile as trimesh parts (z-up) with its floor texture, wall atlas and ceiling texture (written as
    ``texture``: png or jpeg)."""
    mesh: TileMesh = store.mesh(baked.tile)
    images = {s: t.image for s, t in baked.textures.items()}
    return tile_scene(mesh, store.grid.bounds(baked.tile), tile_key(baked.tile), images, baked.wall_uv, texture,
                      texel_states(baked))


def texel_states(baked: BakedTile) -> dict[Surface, np.ndarray]:
    """Each textured surface's (H, W) uint8 TexelState, texel for texel as its texture (row 0 at max y)."""
    return {s: t.state if s == Surface.WALL else t.state[::-1] for s, t in baked.textures.items()}

"""What a bake reads before it runs, and the tiles around it: the static twin's part (:class:`BakeStatics`) and
the sums of the neighbours (:class:`Halo`), read once and handed to the bake (:mod:`parkingtwin.tiles.bake`).

A bake smooths seams and infers never-seen texels across tile borders: the floor and the ceiling read each
neighbour's texels within ``r`` of the border (a :class:`Ring`), a wall strip the columns of the wall it runs on into
nearest the border (a :class:`WallEnd`). :func:`read_halo` reads what one bake reads and no more (:class:`Reach`:
an incremental bake far from a border reads no neighbour), from where :class:`HaloSources` says: the worker's own
states, or the store's committed ones. The bake itself then reads nothing but the tile's state and these.

A wall the tiles cut at a border is two segments, one in each tile, meeting at the border point in the same direction
(their normals both face the free floor); :func:`wall_links` finds them from the tiles' static wall segments. The
samples are in segment, column, row order (:func:`parkingtwin.geometry.samples.wall_positions`), so the first or last
``r`` columns of a segment are one contiguous span of its tile's wall sums.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from parkingtwin.geometry import Surface, TileSamples
from parkingtwin.geometry.paint import PALETTE, plan_texture
from parkingtwin.inpaint import prior_kinds

from .grid import TileId
from .prior_gain import prior_gain, prior_rgb
from .shown_exposure import shown_gain, shown_rgb_u8
from .store import TileStore

__all__ = ["BandReader", "WallReader", "HaloSources", "FROM_STORE", "Ring", "Halo", "Reach", "read_halo", "ring_span",
           "ring_spans", "WallLink", "WallEnd", "INFER_REACH_M", "infer_columns", "wall_links", "wall_reach", "Window",
           "wall_windows", "window_samples", "linked_ends", "neighbour_span",
           "FloorPrior", "BakeStatics", "read_statics"]

BandReader = Callable[[TileId, slice, slice], torch.Tensor]  # (tile, rows, columns) -> (C, h, w) floor or ceiling sums
WallReader = Callable[[TileId, slice], torch.Tensor]  # (tile, samples) -> (C, m) wall sums
Rect = tuple[int, int, int, int]  # rows y0, y1 and columns x0, x1 (half-open)


@dataclass(frozen=True)
class HaloSources:
    """Where a bake reads the sums around its tile, per surface: ``bands[Surface.FLOOR]`` and
    ``bands[Surface.CEILING]`` (a :data:`BandReader`), ``bands[Surface.WALL]`` (a :data:`WallReader`); a surface not
    given reads the neighbours' committed states from the store. ``own(ys, xs)``: where the tile's own floor sums
    (C, h, w) are read, window by window (default: the state's)."""

    bands: dict[Surface, Callable] = field(default_factory=dict)
    own: Callable[[slice, slice], torch.Tensor] | None = None


FROM_STORE = HaloSources()  # every neighbour's committed state, read from the store


def ring_span(target: tuple[int, int], source0: int, window: tuple[int, int]) -> tuple[slice, slice] | None:
    """A block's rows ``target`` (padded grid) read from rows ``source0``...: the part inside ``window``, as (rows
    of the source, rows of the window); None when they do not meet."""
    a, b = max(target[0], window[0]), min(target[1], window[1])
    if a >= b:
        return None
    off = source0 - target[0]
    return slice(a + off, b + off), slice(a - window[0], b - window[0])


def ring_spans(n: int, r: int) -> dict[int, tuple[tuple[int, int], int]]:
    """Per offset (-1, 0, 1): the padded rows (or columns) a block fills and the first source row it reads."""
    return {-1: ((0, r), n - r), 0: ((r, r + n), 0), 1: ((r + n, 2 * r + n), 0)}


@dataclass(frozen=True)
class Ring:
    """The sums of a tile's neighbours within ``r`` texels of its (n, n) grid (its floor or its ceiling), as far as a
    bake reads them: ``blocks[(di, dj)]`` = (sums (C, h, w) of neighbour (i + di, j + dj), its first row and column
    there), rows along +y and columns along +x. Only the neighbours the bake reads are there."""

    blocks: dict[tuple[int, int], tuple[torch.Tensor, int, int]]

    def read(self, offset: tuple[int, int], ys: slice, xs: slice) -> torch.Tensor | None:
        """(C, h, w) the neighbour's sums in its rows ``ys`` and columns ``xs`` (within what was read), or None where
        the ring holds no block of it."""
        block = self.blocks.get(offset)
        if block is None:
            return None
        sums, y0, x0 = block
        return sums[:, ys.start - y0:ys.stop - y0, xs.start - x0:xs.stop - x0]


# how far a wall's inference reads into the wall it runs on into: far enough that an unseen stretch at the border is
# filled from the same seen texels on both sides (the mean step there on tests/tiles/test_bake.py's walls: 25.3
# levels with the seam radius, 20 cm, 10.0 with 3 m, against 29.6 alone; as seen on the demo, benchmarks/RESULTS.md)
INFER_REACH_M = 3.0
_MEET_M = 1e-3  # segment ends this close meet
_PARALLEL = 0.999  # cosine of the angle under which two segments run on as one wall


@dataclass(frozen=True)
class WallLink:
    """Segment ``segment`` of a tile runs on into segment ``theirs`` of tile ``neighbour``: at its end b into their
    start a (``at_end``), or at its start a from their end b."""

    segment: int
    at_end: bool
    neighbour: TileId
    theirs: int


@dataclass(frozen=True)
class WallEnd:
    """The wall a tile's segment runs on into (``link``), its ``columns`` nearest the border: ``sums`` (C, columns *
    rows) float32 in sample order (read once before a bake, :func:`read_halo`)."""

    link: WallLink
    columns: int
    sums: torch.Tensor


def _directions(walls: np.ndarray) -> np.ndarray:
    d = walls[:, 1] - walls[:, 0]
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


def wall_links(store: TileStore, tile: TileId) -> list[WallLink]:
    """The tile's wall segments that run on into a neighbouring tile's (the store's static wall segments)."""
    mine = store.samples(tile).walls
    if not len(mine):
        return []
    out, d, existing = [], _directions(mine), set(store.tiles)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            nb = (tile[0] + di, tile[1] + dj)
            if nb == tile or nb not in existing:
                continue
            theirs = store.samples(nb).walls
            if not len(theirs):
                continue
            parallel = d @ _directions(theirs).T > _PARALLEL  # (W, W')
            for at_end, a, b in ((True, 1, 0), (False, 0, 1)):
                meet = np.linalg.norm(mine[:, None, a] - theirs[None, :, b], axis=2) < _MEET_M
                out += [WallLink(int(k), at_end, nb, int(j)) for k, j in zip(*np.nonzero(meet & parallel),
                                                                              strict=True)]
    return out


def infer_columns(store: TileStore) -> int:
    """:data:`INFER_REACH_M` in wall columns."""
    return max(1, round(INFER_REACH_M / store.geometry.wall_texel_m))


def _starts(samples: TileSamples) -> np.ndarray:
    """(W,) int64 the first sample of each segment."""
    cols = np.asarray(samples.wall_columns, np.int64)
    return (np.cumsum(cols) - cols) * samples.wall_rows


def neighbour_span(samples: TileSamples, segment: int, first: bool, r: int) -> tuple[slice, int]:
    """The samples of the first (or last) ``r`` columns of a segment (fewer if it is shorter) and their count of
    columns."""
    cols, rows = int(samples.wall_columns[segment]), samples.wall_rows
    k = min(r, cols)
    c0 = 0 if first else cols - k
    s = int(_starts(samples)[segment])
    return slice(s + c0 * rows, s + (c0 + k) * rows), k


def wall_reach(store: TileStore, tile: TileId, changed: tuple[int, int], r: int) -> dict[TileId, tuple[int, int]]:
    """The neighbours whose walls' bake a change of the tile's wall samples ``changed`` (start, stop) alters: those a
    segment runs on into, where the change is within ``r`` columns of that end; each with the span (start, stop) of
    its samples that holds the segments run on into."""
    samples = store.samples(tile)
    out: dict[TileId, tuple[int, int]] = {}
    for link in wall_links(store, tile):
        span, _ = neighbour_span(samples, link.segment, not link.at_end, r)
        if changed[0] < span.stop and span.start < changed[1]:
            theirs = store.samples(link.neighbour)
            start = int(_starts(theirs)[link.theirs])
            stop = start + int(theirs.wall_columns[link.theirs]) * theirs.wall_rows
            was = out.get(link.neighbour, (start, stop))
            out[link.neighbour] = (min(was[0], start), max(was[1], stop))
    return out


Window = tuple[int, int, int]  # a wall segment's columns: segment, first, stop (half-open)


def wall_windows(samples: TileSamples, span: tuple[int, int], m: int) -> list[Window]:
    """The columns of the tile's wall segments within ``m`` columns of the samples ``span`` (start, stop), segment
    by segment (a span is contiguous in segment, column, row order), clipped to each segment."""
    cols, rows = np.asarray(samples.wall_columns, np.int64), samples.wall_rows
    starts = _starts(samples)
    ends = starts + cols * rows
    first = int(np.searchsorted(ends, span[0], "right"))
    stop = int(np.searchsorted(starts, span[1], "left"))
    out = []
    for k in range(first, stop):
        c0 = max((span[0] - int(starts[k])) // rows, 0)
        c1 = min(-(-(span[1] - int(starts[k])) // rows), int(cols[k]))
        out.append((k, max(c0 - m, 0), min(c1 + m, int(cols[k]))))
    return out


def window_samples(samples: TileSamples, windows: list[Window]) -> np.ndarray:
    """(m,) int64 the tile's wall samples in ``windows``, in their order."""
    rows, starts = samples.wall_rows, _starts(samples)
    parts = [np.arange(int(starts[k]) + c0 * rows, int(starts[k]) + c1 * rows) for k, c0, c1 in windows]
    return np.concatenate(parts) if parts else np.zeros(0, np.int64)


def linked_ends(samples: TileSamples, links: list[WallLink], windows: list[Window] | None = None) -> list[WallLink]:
    """The ``links`` whose end of their segment is in one of ``windows`` (default every segment whole)."""
    if windows is None:
        return list(links)
    every = np.asarray(samples.wall_columns, np.int64)
    starts = {k for k, c0, _ in windows if c0 == 0}
    stops = {k for k, _, c1 in windows if c1 == every[k]}
    return [link for link in links if link.segment in (stops if link.at_end else starts)]


@dataclass(frozen=True)
class Halo:
    """What a bake reads around its tile: the floor's and the ceiling's :class:`Ring` (a surface not read: absent)
    and the walls' ends (:class:`WallEnd`)."""

    rings: dict[Surface, Ring] = field(default_factory=dict)
    walls: tuple[WallEnd, ...] = ()


@dataclass(frozen=True)
class Reach:
    """How far a bake reads around its tile: per grid surface (floor, ceiling) the radius ``r`` and the window of
    the padded (n + 2r)^2 grid it reads (:class:`Rect`); the walls' columns at each linked end and the windows
    (segment, first, stop columns; None: every segment whole) whose ends are read (0 columns: none)."""

    grids: dict[Surface, tuple[int, Rect]] = field(default_factory=dict)
    wall_columns: int = 0
    wall_windows: list[Window] | None = None


def _readers(store: TileStore, sources: HaloSources, device: torch.device) -> tuple[dict[Surface, BandReader],
                                                                                   WallReader]:
    """The neighbours' readers per grid surface and of the walls (default: the store's committed states)."""
    bands = sources.bands
    grids = {s: bands.get(s) or (lambda t, ys, xs, s=s: store.load_band(t, ys, xs, device, s))
             for s in (Surface.FLOOR, Surface.CEILING)}
    walls = bands.get(Surface.WALL) or (lambda t, span: store.load_band(t, span, slice(None), device, Surface.WALL))
    return grids, walls


def _ring(read: BandReader, tile: TileId, existing: set[TileId], n: int, r: int, window: Rect) -> Ring:
    """The neighbours' sums within ``r`` of the border that ``window`` (padded grid) covers."""
    spans, blocks = ring_spans(n, r), {}
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            nb = (tile[0] + di, tile[1] + dj)
            if nb == tile or nb not in existing:
                continue
            rows, cols = ring_span(*spans[dj], window[:2]), ring_span(*spans[di], window[2:])
            if rows is not None and cols is not None:  # (only the part in the window: a store reads its chunks)
                (ys, _), (xs, _) = rows, cols
                blocks[(di, dj)] = (read(nb, ys, xs), ys.start, xs.start)
    return Ring(blocks)


def read_halo(store: TileStore, statics: BakeStatics, sources: HaloSources, reach: Reach,
              device: torch.device) -> Halo:
    """The sums around the tile of ``statics`` a bake reads (``reach``), read once from ``sources`` on ``device``."""
    tile = statics.tile
    grids, walls = _readers(store, sources, device)
    existing = set(store.tiles)
    rings = {}
    for surface, (r, window) in reach.grids.items():
        n = statics.n if surface == Surface.FLOOR else statics.nc
        rings[surface] = _ring(grids[surface], tile, existing, n, r, window)
    ends = []
    if reach.wall_columns:
        for link in linked_ends(statics.samples, wall_links(store, tile), reach.wall_windows):
            span, k = neighbour_span(store.samples(link.neighbour), link.theirs, link.at_end, reach.wall_columns)
            ends.append(WallEnd(link, k, walls(link.neighbour, span)))
    return Halo(rings, tuple(ends))


@dataclass(frozen=True)
class FloorPrior:
    """The map's drawing over a tile's floor and ``r`` texels around it, where the inference reads the neighbours'
    seen texels too: image (N + 2r, N + 2r, 3) uint8, row 0 at max y; kinds (N + 2r, N + 2r) uint8 each texel's
    colour of the drawing (:func:`parkingtwin.inpaint.prior_kinds`); inner (N, N, 3) the tile's own. A tile's drawing
    never changes: made at its first bake, shared by the next."""

    image: np.ndarray
    kinds: np.ndarray
    r: int
    inner: np.ndarray


@dataclass(frozen=True)
class BakeStatics:
    """What a bake reads of the static twin for one tile: its samples (the texel grids and the wall strips), its
    floor's and ceiling's texels per side (``n``, ``nc``; 0: no ceiling), each surface's texel spacing (``texels``,
    metres), the priors as the store's bakes show them (walls and ceiling: (3,) uint8), the wall inference's reach in
    columns, for a tile's first bake, the map's drawing of its floor (None: the previous bake's), and the gain its
    colours are shown at (:mod:`parkingtwin.tiles.shown_exposure`; the priors and the drawing include it)."""

    tile: TileId
    samples: TileSamples
    n: int
    nc: int
    texels: dict[Surface, float]
    priors: dict[Surface, np.ndarray]
    infer_columns: int
    drawing: FloorPrior | None = None
    shown: float = 1.0


def _floor_prior(store: TileStore, tile: TileId, n: int, r: int, device: torch.device, shown: float) -> FloorPrior:
    """The tile's drawing (``n`` texels a side) with a border of ``r`` texels (one drawing: the tile's is its middle,
    so that lines crossing the border are drawn alike on both), shown ``shown`` times brighter."""
    spaces, marks = store.plan_geometry()
    texel = store.geometry.floor_texel_m
    x0, y0, x1, y1 = store.grid.bounds(tile)
    drawing = plan_texture(spaces, marks, (x0 - r * texel, y0 - r * texel, x1 + r * texel, y1 + r * texel), texel)
    kinds = prior_kinds(drawing, PALETTE, device)  # of the drawing's own colours, before the gain
    wide = shown_rgb_u8(np.clip(drawing * prior_gain(store, Surface.FLOOR) + 0.5, 0, 255).astype(np.uint8), shown)
    return FloorPrior(wide, kinds, r, wide[r:r + n, r:r + n].copy())


def read_statics(store: TileStore, tile: TileId, drawing_r: int | None = None,
                 device: torch.device | str = "cpu") -> BakeStatics:
    """What a bake of ``tile`` reads of the static twin in ``store``; with ``drawing_r``, the floor's drawing with a
    border of that many texels (its kinds on ``device``)."""
    samples = store.samples(tile)
    n, nc = samples.floor_mask.shape[0], samples.ceiling_mask.shape[0]
    shown = shown_gain(store)
    priors = {s: shown_rgb_u8(prior_rgb(store, s), shown) for s in (Surface.WALL, Surface.CEILING)}
    drawing = _floor_prior(store, tile, n, drawing_r, torch.device(device), shown) if drawing_r is not None else None
    g = store.geometry
    texels = {Surface.FLOOR: g.floor_texel_m, Surface.WALL: g.wall_texel_m, Surface.CEILING: g.ceiling_texel_m}
    return BakeStatics(tile, samples, n, nc, texels, priors, infer_columns(store), drawing, shown)

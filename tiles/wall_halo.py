"""Walls across tile borders: the wall strips that run on into a neighbouring tile, and a tile's wall samples with up
to ``r`` columns of the continuing wall at each end that runs on, so that seam smoothing (the seam radius) and
inference (:data:`INFER_REACH_M`) read across the border.

A wall the tiles cut at a border is two segments, one in each tile, meeting at the border point in the same direction
(their normals both face the free floor); :func:`wall_links` finds them from the tiles' static wall segments. The
samples are in segment, column, row order (:func:`parkingtwin.geometry.samples.wall_positions`), so the first or last
``r`` columns of a segment are one contiguous span of its tile's wall sums.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from parkingtwin.fusion import ColourMode, resolve_tiers
from parkingtwin.geometry import TileSamples

from .grid import TileId
from .store import TileStore

__all__ = ["WallLink", "WallGetter", "INFER_REACH_M", "infer_columns", "wall_links", "wall_reach", "Window",
           "wall_windows", "window_samples", "bordered_walls"]

WallGetter = Callable[[TileId, slice], torch.Tensor]  # (tile, samples) -> (C, m) wall sums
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


def _span(samples: TileSamples, segment: int, first: bool, r: int) -> tuple[slice, int]:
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
        span, _ = _span(samples, link.segment, not link.at_end, r)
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


def bordered_walls(store: TileStore, tile: TileId, rgb: np.ndarray, state: np.ndarray, band: WallGetter,
                   mode: ColourMode, r: int, windows: list[Window] | None = None) -> tuple[np.ndarray, np.ndarray,
                                                                                np.ndarray, np.ndarray]:
    """The tile's wall samples (of ``windows``, default every segment whole) with, at each end of a segment that
    runs on into a neighbour's (where the window reaches it), up to ``r`` columns of the continuing wall's fused
    colours (``band`` reads its wall sums; resolved as ``mode``).

    Args:
        rgb: (M, 3) uint8 the windows' wall sample colours, state: (M,) uint8 their TexelState (window, column, row).

    Returns:
        the widened windows' columns (W,) int64, their samples' colours (Mw, 3) uint8 and states (Mw,) uint8 (in the
        same order), and (M,) int64 where each of the windows' samples is among them.
    """
    samples = store.samples(tile)
    every = np.asarray(samples.wall_columns, np.int64)
    windows = windows if windows is not None else [(k, 0, int(c)) for k, c in enumerate(every)]
    cols, rows = np.array([c1 - c0 for _, c0, c1 in windows], np.int64), samples.wall_rows
    lead, trail, pieces = np.zeros_like(cols), np.zeros_like(cols), []
    at_start = {k: j for j, (k, c0, _) in enumerate(windows) if c0 == 0}
    at_stop = {k: j for j, (k, _, c1) in enumerate(windows) if c1 == every[k]}
    for link in wall_links(store, tile):
        j = (at_stop if link.at_end else at_start).get(link.segment)
        if j is None:
            continue
        span, k = _span(store.samples(link.neighbour), link.theirs, link.at_end, r)  # their first columns follow
        (trail if link.at_end else lead)[j] = k  # my end, their last lead my start
        pieces.append((link, j, span, k))
    wide = cols + lead + trail
    wstart = (np.cumsum(wide) - wide) * rows
    seg = np.repeat(np.arange(len(cols)), cols * rows)
    own = wstart[seg] + lead[seg] * rows + np.arange(len(seg)) - ((np.cumsum(cols) - cols) * rows)[seg]
    out_rgb = np.zeros((int(wide.sum()) * rows, 3), np.uint8)
    out_state = np.zeros(len(out_rgb), np.uint8)
    out_rgb[own], out_state[own] = rgb, state
    for link, j, span, k in pieces:
        c, o = resolve_tiers(band(link.neighbour, span), mode)
        at = int(wstart[j]) + (int(lead[j] + cols[j]) if link.at_end else 0) * rows
        out_rgb[at:at + k * rows] = (c.clamp(0, 1) * 255 + 0.5).to(torch.uint8).cpu().numpy()
        out_state[at:at + k * rows] = o.cpu().numpy()
    return wide, out_rgb, out_state, own

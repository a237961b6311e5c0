"""How the twin's colours compare with the priors it shows where nothing was seen: one gain per surface and channel.

Where no frame saw any texel of a texture (a wall no camera faced, a tile off the route), a bake shows the prior: the
map's drawing on the floor, one neutral colour on walls and ceiling (:data:`~parkingtwin.tiles.export.SURFACE_RGB`),
in absolute colours. The twin's seen colours are at its frames' reference exposure, which for a raw recording is
the self-calibration's (:mod:`parkingtwin.selfcal`), and at the lot's own paint and light: beside them, a prior
at its absolute colour stood out (a raw demo twin's prior texels scored 6.3 dB as seen, its seen ones 33.6). So a
store fused from frames whose exposure was estimated keeps, per surface, the median gain of the seen texels over
their prior (``attrs["prior_gain"]``), measured after fusion, and a bake shows the priors times it (the inference, a
gain over the prior, is unchanged by it): 12.7 dB there. The absolute priors are drawn for a calibrated twin, and
beside one they do better than the median of its seen colours (15.9 dB against 12.4 on the demo): a store of
calibrated frames keeps them.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from parkingtwin.fusion import ColourMode, resolve_tiers
from parkingtwin.geometry import Surface
from parkingtwin.geometry.paint import FLOOR_RGB
from parkingtwin.texels import TexelState

from .export import SURFACE_RGB
from .grid import TileId
from .store import TileStore

__all__ = ["GAIN_RANGE", "measure_prior_gain", "prior_gain", "prior_rgb", "write_prior_gain"]

GAIN_RANGE = (0.25, 4.0)  # the gains are clipped to this: beyond it, a surface's seen colours say little of its prior
_STEP = 7  # every 7th texel of a tile is read: the median of a lot's texels needs no more
_PRIORS = {Surface.FLOOR: FLOOR_RGB, Surface.WALL: SURFACE_RGB[Surface.WALL],
           Surface.CEILING: SURFACE_RGB[Surface.CEILING]}


def measure_prior_gain(store: TileStore, tiles: Iterable[TileId],
                       mode: ColourMode = ColourMode.C) -> dict[str, list[float]]:
    """Per surface (floor, wall, ceiling), the median over the committed seen texels of ``tiles`` of their colour
    (sRGB) over the prior's, per channel; a surface nothing saw is left out."""
    seen: dict[Surface, list[np.ndarray]] = {s: [] for s in _PRIORS}
    for tile in tiles:
        state = store.load_state(tile)
        for surface, acc in ((Surface.FLOOR, state.floor), (Surface.WALL, state.wall),
                             (Surface.CEILING, state.ceiling)):
            if acc.shape[1] == 0:
                continue
            rgb, st = resolve_tiers(acc[:, ::_STEP], mode)
            keep = st != TexelState.PRIOR
            if bool(keep.any()):
                seen[surface].append(rgb[keep].numpy())
    out = {}
    for surface, parts in seen.items():
        if parts:
            colour = np.concatenate(parts) * 255.0
            gain = np.median(np.maximum(colour, 1.0) / np.asarray(_PRIORS[surface], np.float64), 0)
            out[surface.name.lower()] = [round(float(g), 4) for g in np.clip(gain, *GAIN_RANGE)]
    return out


def write_prior_gain(store: TileStore, gains: dict[str, list[float]]) -> None:
    """Keep ``gains`` (:func:`measure_prior_gain`) in the store for its bakes, beside those of surfaces not in it."""
    merged = {**store.attrs.get("prior_gain", {}), **gains}
    store.root.attrs["prior_gain"] = merged
    store.attrs["prior_gain"] = merged  # the open store's view of its attributes


def prior_gain(store: TileStore, surface: Surface) -> np.ndarray:
    """(3,) float32 the store's gain of ``surface``'s prior (ones where none was measured)."""
    return np.asarray(store.attrs.get("prior_gain", {}).get(surface.name.lower(), (1.0, 1.0, 1.0)), np.float32)


def prior_rgb(store: TileStore, surface: Surface) -> np.ndarray:
    """(3,) uint8 the neutral prior of walls or ceiling as the store's bakes show it."""
    return np.clip(SURFACE_RGB[surface] * prior_gain(store, surface) + 0.5, 0, 255).astype(np.uint8)

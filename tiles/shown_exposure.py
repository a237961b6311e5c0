"""The exposure a self-calibrated twin is shown at: the median of the exposures of the frames fused into it.

A raw recording's frames are brought to one reference exposure by the self-calibration (:mod:`parkingtwin.selfcal`):
that of the camera's first frame, normally exposed. Where a robot happened to start says little of how the lot looks
to its camera: a route that starts at the bright entrance made the demo's twin 1.5 stops darker than the lot at the
exposure its camera mostly used. So a bake shows the twin at the median of its frames' estimated exposures, the
camera's typical frame over the route: colours (and priors) times ``2^ev`` in linear light
(:func:`parkingtwin.color.srgb_times`). The estimates are kept in the store as a histogram (1/32 stop bins), which
runs and writers merge by adding, in constant memory; a twin whose frames all came with their exposure (a
calibrated folder, a driver's exposure topic) has none and is shown at its reference.

The accumulators are not changed: the gain is the bake's, so that a new median (more frames) is one more bake.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from parkingtwin.selfcal import srgb_decode, srgb_encode

from .store import TileStore
from .store_artefacts import SHOWN_KEY as _KEY

__all__ = ["EV_STEP", "add_evs", "median_ev", "merge_shown_exposure", "shown_ev", "shown_gain", "shown_rgb_u8",
           "write_shown_exposure"]

EV_STEP = 1 / 32  # stops a bin of the histogram
_SPAN = 16.0  # the histogram covers -16 to +16 stops (estimates beyond are clipped into its ends)
_BINS = int(2 * _SPAN / EV_STEP)


def add_evs(hist: dict[int, int], evs: Iterable[float]) -> dict[int, int]:
    """``hist`` (bin -> frames) with the exposures ``evs`` (stops, one a frame) added; returns ``hist``."""
    e = np.asarray(list(evs), np.float64)
    e = e[np.isfinite(e)]
    bins, counts = np.unique(np.clip(np.floor((e + _SPAN) / EV_STEP), 0, _BINS - 1).astype(np.int64),
                             return_counts=True)
    for b, c in zip(bins.tolist(), counts.tolist(), strict=True):
        hist[b] = hist.get(b, 0) + c
    return hist


def median_ev(hist: dict[int, int]) -> float:
    """The median exposure (stops; the middle of its bin) of histogram ``hist``; 0 when it is empty."""
    if not hist:
        return 0.0
    bins = np.array(sorted(hist), np.int64)
    cum = np.cumsum([hist[b] for b in bins.tolist()])
    b = int(bins[int(np.searchsorted(cum, cum[-1] / 2.0))])
    return (b + 0.5) * EV_STEP - _SPAN


def write_shown_exposure(store: TileStore, evs: Iterable[float]) -> float:
    """Add the estimated exposures ``evs`` (stops, one a fused frame) to the store's histogram and keep its median
    for the bakes; returns it. Where the median moved, every stored bake (each records the exposure it was shown
    at) is dirty (:meth:`TileStore.dirty_tiles`): the next bake of the store (``reconstruct``'s, ``bake``) makes
    them all again."""
    return merge_shown_exposure(store, add_evs({}, evs))[0]


def merge_shown_exposure(store: TileStore, hist: dict[int, int], min_step: float = 0.0,
                         persist: bool = True) -> tuple[float, bool]:
    """Add histogram ``hist`` (:func:`add_evs`) to the store's and keep the median for the bakes where it moved by
    at least ``min_step`` stops (a live worker's: its bakes are not all made again for every frame's change);
    ``persist`` false: only the open store's view is changed, unless the median moved (a live worker writes it
    with its commits). Returns the exposure shown and whether it moved."""
    before = shown_ev(store)
    old = store.attrs.get(_KEY, {}).get("histogram", {})
    merged = dict(hist)
    for k, v in old.items():
        merged[int(k)] = merged.get(int(k), 0) + int(v)
    ev = median_ev(merged)
    moved = abs(ev - before) >= max(min_step, 1e-9) or (_KEY not in store.attrs and ev != 0.0)
    value = {"ev": round(ev if moved else before, 5), "frames": int(sum(merged.values())),
             "histogram": {str(k): v for k, v in sorted(merged.items())}}
    if persist or moved:
        store.root.attrs[_KEY] = value
    store.attrs[_KEY] = value  # the open store's view of its attributes
    return value["ev"], moved


def shown_ev(store: TileStore) -> float:
    """The exposure (stops above the twin's reference) the store's bakes show its twin at (0: none estimated)."""
    return store.shown_ev()


def shown_gain(store: TileStore) -> float:
    """The linear gain the store's bakes show its twin at (1: at its reference; no exposure was estimated)."""
    return float(2.0 ** shown_ev(store))


def shown_rgb_u8(rgb: np.ndarray, gain: float) -> np.ndarray:
    """(..., 3) uint8 sRGB -> the same ``gain`` times brighter in linear light, uint8 (``rgb`` when ``gain`` is 1)."""
    if gain == 1.0:
        return rgb
    lin = srgb_decode(np.asarray(rgb, np.float32) / 255.0) * np.float32(gain)
    return np.clip(srgb_encode(lin) * 255.0 + 0.5, 0, 255).astype(np.uint8)

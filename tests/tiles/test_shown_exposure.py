"""The exposure a self-calibrated twin is shown at: the median of its frames' estimates, applied by every bake."""

import numpy as np
from state_helpers import frames_along, fuse_frames

from parkingtwin.geometry import Surface
from parkingtwin.selfcal import srgb_decode
from parkingtwin.texels import TexelState
from parkingtwin.tiles.bake import bake_tile
from parkingtwin.tiles.build import bake_store
from parkingtwin.tiles.cache import TileCache
from parkingtwin.tiles.shown_exposure import (
    EV_STEP,
    add_evs,
    median_ev,
    merge_shown_exposure,
    shown_ev,
    write_shown_exposure,
)
from parkingtwin.tiles.state import Changes


def test_the_histograms_median_is_the_frames_median_and_merges_by_adding():
    rng = np.random.default_rng(4)
    a, b = rng.normal(0.8, 0.6, 301), rng.normal(-0.5, 0.3, 200)
    assert abs(median_ev(add_evs({}, a)) - np.median(a)) <= EV_STEP
    both = add_evs(add_evs({}, a), b)
    assert abs(median_ev(both) - np.median(np.concatenate([a, b]))) <= EV_STEP
    assert median_ev({}) == 0.0 and add_evs({}, [np.nan]) == {}  # a frame without an estimate counts for nothing


def _lin(img: np.ndarray) -> np.ndarray:
    return srgb_decode(img.astype(np.float32) / 255)


def _fused_tile(fresh_store):
    """A store with six frames fused and its most fused tile's state."""
    store = fresh_store()
    with TileCache(store) as cache:
        fuse_frames(cache, frames_along(store, 6))
        tile = max(cache.tiles, key=lambda t: cache.tiles[t].frames)
        return store, tile, cache.tiles[tile]


def test_a_bake_shows_the_twin_at_its_frames_median_exposure(fresh_store):
    store, tile, state = _fused_tile(fresh_store)
    bake_store(store)
    assert store.baked_version(tile) == state.version
    at_reference = bake_tile(store, tile, state)
    assert abs(write_shown_exposure(store, [1.0 + EV_STEP / 2] * 5 + [-3.0] * 2) - (1.0 + EV_STEP / 2)) < 1e-4
    assert tile in store.dirty_tiles()  # its bake was shown at the last exposure: baked again
    bake_store(store)
    assert store.dirty_tiles() == []
    shown = bake_tile(store, tile, state)
    assert shown.shown == 2.0 ** shown_ev(store) and at_reference.shown == 1.0
    F = Surface.FLOOR
    seen = at_reference.textures[F].state == TexelState.OBSERVED
    ratio = _lin(shown.textures[F].image)[seen] / np.maximum(_lin(at_reference.textures[F].image)[seen], 1e-6)
    dark = (_lin(at_reference.textures[F].image)[seen] > 0.02) & (_lin(at_reference.textures[F].image)[seen] < 0.4)
    assert abs(float(np.median(ratio[dark])) - shown.shown) < 0.05  # twice as bright in linear light
    prior = at_reference.wall_state == TexelState.PRIOR  # the priors too
    if prior.any():
        assert (_lin(shown.wall_rgb[prior]).mean() > 1.5 * _lin(at_reference.wall_rgb[prior]).mean())


def test_a_bake_at_a_new_shown_exposure_does_not_build_on_the_last(fresh_store):
    store, tile, state = _fused_tile(fresh_store)
    before = bake_tile(store, tile, state)
    ev, moved = merge_shown_exposure(store, add_evs({}, [0.02] * 3), min_step=0.125)
    assert moved and abs(ev - EV_STEP / 2) < 1e-4  # the first estimates: shown at once (the bin's middle)
    ev2, moved2 = merge_shown_exposure(store, add_evs({}, [0.06] * 9), min_step=0.125)
    assert not moved2 and ev2 == ev  # a move under the step is not shown live
    merge_shown_exposure(store, add_evs({}, [1.0] * 50), min_step=0.125)
    inc = bake_tile(store, tile, state, previous=before, changed=Changes())  # nothing changed but the exposure
    whole = bake_tile(store, tile, state)
    assert inc.shown == whole.shown != before.shown
    assert all(np.array_equal(inc.textures[s].image, whole.textures[s].image) for s in whole.textures)

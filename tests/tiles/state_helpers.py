"""Shared by the tile-state tests: synthetic frames along a line, fused through a cache, and the colours they
give."""

import numpy as np
import torch

from parkingtwin.fusion import resolve
from parkingtwin.tiles.synthetic import synthetic_update


def frames_along(store, count=12, seed=0):
    """Synthetic updates along a line through the lot, as (robot, seq, {tile: observations})."""
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = 5.0, 5.0, store.grid.ni * store.grid.size_m - 5, store.grid.nj * store.grid.size_m - 5
    out = []
    for k in range(count):
        t = k / max(count - 1, 1)
        out.append((f"r{k % 2}", k, synthetic_update(store, np.array([x0 + t * (x1 - x0), y0 + t * (y1 - y0)]), rng,
                                                      per_tile=5000)))
    return out


def fuse_frames(cache, frames):
    for robot, seq, update in frames:
        for tile, obs in update.items():
            cache.fuse(tile, robot, seq, obs)


def colours_of(store):
    out = {}
    for t in store.tiles:
        s = store.load_state(t)
        out[t] = (resolve(s.floor)[0], resolve(s.wall)[0], resolve(s.floor, "A")[0], resolve(s.ceiling)[0])
    return out


def assert_same_colours(a, b, tol=1e-5):
    assert a.keys() == b.keys()
    for t in a:
        for x, y in zip(a[t], b[t], strict=False):
            assert torch.allclose(x, y, atol=tol), t

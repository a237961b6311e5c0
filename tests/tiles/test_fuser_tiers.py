"""The fallback tier: grazing views of the floor are kept apart from the paper's fusion, which they leave unchanged."""

import dataclasses

import numpy as np
import torch

from parkingtwin.camera import Intrinsics
from parkingtwin.fusion import CHANNELS, WeightParams, resolve_tiers
from parkingtwin.geometry import Surface
from parkingtwin.texels import TexelState
from parkingtwin.tiles.cache import TileCache
from parkingtwin.tiles.fuser import FrameFuser

_W2 = CHANNELS.index("w2")
K = Intrinsics.zed(320, 180)


def _level_pose(x: float, y: float, heading: float, z: float = 1.5) -> np.ndarray:
    """A camera at (x, y, z) looking level along ``heading`` (radians from +x): OpenCV axes, x right, y down."""
    f = np.array([np.cos(heading), np.sin(heading), 0.0])
    right = np.array([np.sin(heading), -np.cos(heading), 0.0])
    T = np.eye(4)
    T[:3, :3] = np.column_stack([right, [0, 0, -1.0], f])
    T[:3, 3] = (x, y, z)
    return T


def _far_view(fuser: FrameFuser) -> tuple[np.ndarray, np.ndarray]:
    """The pose, among level views from the centres of the tiles, that sees the most floor beyond 6 m, and its
    model depth."""
    best = (-1, None, None)
    S = fuser.store.grid.size_m
    for i, j in fuser.store.tiles:
        for a in np.linspace(0, 2 * np.pi, 8, endpoint=False):
            T = _level_pose((i + 0.5) * S, (j + 0.5) * S, a)
            r = fuser.rc.render(K, T, 1)
            face = r["face"].reshape(r["depth"].shape)
            floor = (face >= 0) & (fuser.rc.face_surface[np.maximum(face, 0)] == Surface.FLOOR)
            far = int((floor & (r["depth"] > 6.0)).sum())
            if far > best[0]:
                best = (far, T, r["depth"])
    assert best[0] > 500, "no level view of the lot sees the floor beyond 6 m"
    return best[1], best[2]


def _fuse(store, weights: WeightParams, T: np.ndarray, depth: np.ndarray) -> dict:
    rng = np.random.default_rng(0)
    rgb = rng.integers(60, 200, (K.height, K.width, 3), dtype=np.uint8)
    with TileCache(store) as cache:
        fuser = FrameFuser(store, cache, weights=weights)
        fuser.fuse("r0", 0, rgb, depth.astype(np.float32), K, T)
        return {t: (s.floor.clone(), s.wall.clone()) for t, s in cache.tiles.items()}


def test_the_second_tier_keeps_grazing_views_apart(fresh_store):
    store = fresh_store("tiered")
    with TileCache(store) as cache:
        T, depth = _far_view(FrameFuser(store, cache))
    tiered = _fuse(store, WeightParams(), T, depth)
    paper = _fuse(fresh_store("paper"), dataclasses.replace(WeightParams(), fallback_angle_zero_deg=0.0), T, depth)
    assert tiered.keys() == paper.keys()
    second = 0
    for t in tiered:
        for a, b in zip(tiered[t], paper[t], strict=True):
            # the paper's channels are the same texel for texel (to float32's rounding: index_add_ on several threads
            # sums a texel's observations in an order that depends on how many there are); the fallback tier is all
            # the tiered run adds
            assert torch.allclose(a[:_W2], b[:_W2], rtol=1e-5, atol=1e-6), t
            assert not b[_W2:].any()
        floor = tiered[t][0]
        only = (floor[_W2] > 0) & (floor[0] == 0)
        second += int(only.sum())
        _, state = resolve_tiers(floor)
        assert torch.equal(state == TexelState.FALLBACK, only)
        assert torch.equal(state == TexelState.OBSERVED, floor[0] > 0)
    assert second > 100  # the far floor, beyond the paper's 75 degrees, is seen by the fallback tier only

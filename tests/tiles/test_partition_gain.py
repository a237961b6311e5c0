"""Raw partitions brought to one reference before their sums are added (parkingtwin/tiles/partition_gain.py)."""

import math

import numpy as np
import pytest
import torch
from state_helpers import frames_along, fuse_frames

from parkingtwin.fusion import CHANNELS, brighter
from parkingtwin.tiles.batch import _reduce, _sparse
from parkingtwin.tiles.cache import TileCache
from parkingtwin.tiles.partition_gain import MIN_SHARED, PartitionAligner, partition_gain
from parkingtwin.tiles.state import FrameLog

W, Y = CHANNELS.index("w"), CHANNELS.index("w_Y")


def _partition(states: dict, robot: str, gain: float = 1.0) -> dict:
    """The fused ``states`` as a partition's result, every colour ``gain`` times brighter, its frames ``robot``'s."""
    log = FrameLog()
    for k in range(3):
        log.add(robot, k)
    return {t: (*(_sparse(brighter(acc, gain)) for acc in (s.floor, s.wall, s.ceiling)), *log.to_arrays())
            for t, s in states.items()}


def _luminance(cache: TileCache) -> np.ndarray:
    parts = [s.wall[Y][s.wall[W] > 0] / s.wall[W][s.wall[W] > 0] for s in cache.tiles.values()]
    return torch.cat(parts).numpy()


def test_a_partition_at_another_reference_is_brought_to_the_twins(fresh_store):
    src = fresh_store("src")
    with TileCache(src) as fused:
        fuse_frames(fused, frames_along(src, 6))
        states = {t: s for t, s in fused.tiles.items() if s.frames}
    store = fresh_store("dst")
    with TileCache(store) as cache:
        aligner = PartitionAligner(cache, _reduce, 0.3)
        aligner.offer("a", _partition(states, "a"), [0.0] * 3)  # the first sets the reference
        assert partition_gain(cache, _partition(states, "x", 2.0), 0.3)[0] == pytest.approx(0.5, rel=0.02)
        one = _luminance(cache)
        aligner.offer("b", _partition(states, "b", 2.0), [1.0] * 3)  # its twin a stop brighter: its frames darker
        both = _luminance(cache)
        assert np.percentile(np.abs(np.log2(both / one)), 90) < 0.01  # added at the twin's reference
        assert [g[0] for g in aligner.gains] == ["a", "b"] and aligner.gains[1][2] >= MIN_SHARED
        assert abs(aligner.gains[1][1] - 0.5) < 0.01
        assert aligner.evs[:3] == [0.0] * 3 and all(abs(e - 2.0) < 0.02 for e in aligner.evs[3:])


def test_a_partition_that_shares_nothing_yet_waits_for_one_that_does(fresh_store):
    src = fresh_store("src")
    with TileCache(src) as fused:
        fuse_frames(fused, frames_along(src, 6))
        states = {t: s for t, s in fused.tiles.items() if s.frames}
    first, *rest = sorted(states)
    store = fresh_store("dst")
    with TileCache(store) as cache:
        aligner = PartitionAligner(cache, _reduce, 0.3)
        aligner.offer("a", _partition({first: states[first]}, "a"), [0.0])
        apart = {t: states[t] for t in rest}
        assert apart  # the frames saw several tiles
        aligner.offer("z", _partition(apart, "z", 4.0), [0.5])  # nothing of the first tile: it waits
        assert [k for k, *_ in aligner.waiting] == ["z"]
        aligner.offer("b", _partition(states, "b", 2.0), [1.0])  # shares the first tile, and reaches the rest
        assert aligner.waiting == [] and [g[0] for g in aligner.gains][:2] == ["a", "b"]
        gain = {k: g for k, g, _ in aligner.gains}["z"]
        assert abs(math.log2(gain) + 2.0) < 0.05  # brought down from four times as bright, once b was added
        aligner.finish()
        assert aligner.waiting == []


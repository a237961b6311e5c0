"""Partitions of a raw recording brought to one reference exposure before their sums are added.

A partition of ``reconstruct --workers`` fuses its frames from zero sums, so its camera's self-calibration
(:mod:`parkingtwin.selfcal`) takes the partition's own first frame as the reference: two partitions of one route
hold the same wall at references stops apart, and adding them as they come made the demo's raw twin 6 dB worse by
the protocol than the single-process run. Contiguous partitions see the same surfaces where they meet, so before a
partition is added, its gain to the twin's reference is measured there: the median, over the samples both hold
with enough weight, of the twin's mean linear luminance over the partition's (``w_Y``), and its sums are made that
much brighter (:func:`parkingtwin.fusion.brighter`). A partition that shares too little with what has been added
waits for one that does; one that never does (a disjoint part of the lot) is added at its own reference.

The first partition added sets the reference; which one does not matter to how the twin looks, which is shown at
its frames' median exposure (:mod:`parkingtwin.tiles.shown_exposure`), their estimates moved by the same gains.
Frames that came with their exposure are at the reference already: their partitions are added as they are.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from parkingtwin.fusion import CHANNELS, brighter, first_tier_means
from parkingtwin.selfcal import SENSOR_Y

from .cache import TileCache

__all__ = ["MIN_SHARED", "PartitionAligner", "partition_gain"]

MIN_SHARED = 200  # samples a partition shares with the twin before its gain is trusted
_W, _WY = CHANNELS.index("w"), CHANNELS.index("w_Y")


def partition_gain(cache: TileCache, states: dict, min_weight: float) -> tuple[float, int]:
    """The linear gain that brings a partition's sums ``states`` (tile -> (floor, wall, ceiling as (columns, (C, K)
    values), log robots, log rows)) to the twin's reference in ``cache``, and how many samples it rests on ((1.0, n)
    when fewer than :data:`MIN_SHARED`): the median of the log ratio of the two mean luminances over the samples
    both hold with at least ``min_weight``."""
    logs = []
    for tile, (floor, wall, ceiling, _, _) in states.items():
        state = cache.get(tile)
        for acc, (cols, values) in ((state.floor, floor), (state.wall, wall), (state.ceiling, ceiling)):
            if not len(cols):
                continue
            twin = first_tier_means(acc, torch.from_numpy(cols).long(), min_weight).numpy()[:, 0]
            w = values[_W]
            theirs = values[_WY] / np.maximum(w, 1e-12)
            ok = (w >= min_weight) & np.isfinite(twin)
            lo, hi = SENSOR_Y  # both in the sensor's range, as the self-calibration compares
            ok &= (twin > lo) & (twin < hi) & (theirs > lo) & (theirs < hi)
            logs.append(np.log2(twin[ok] / theirs[ok]))
    shared = np.concatenate(logs) if logs else np.zeros(0)
    if len(shared) < MIN_SHARED:
        return 1.0, len(shared)
    return float(2.0 ** np.median(shared)), len(shared)


def _brighter_states(states: dict, gain: float) -> dict:
    """``states`` (as :func:`partition_gain`'s) with every accumulator made ``gain`` times brighter."""
    if gain == 1.0:
        return states
    return {tile: (*((cols, brighter(torch.from_numpy(v), gain).numpy()) for cols, v in parts[:3]), *parts[3:])
            for tile, parts in states.items()}


@dataclass
class PartitionAligner:
    """Partition results added into ``cache`` by ``add(cache, states)`` as they come, each raw one (``estimates``:
    its frames' estimated exposures, stops; none: the frames' exposure was known) once it shares
    :data:`MIN_SHARED` samples with what was added (:meth:`offer`), the rest at their own reference (:meth:`finish`).
    ``gains``: each raw partition's (its key, gain, samples shared); ``evs``: the estimates at the twin's reference."""

    cache: TileCache
    add: Callable[[TileCache, dict], None]
    min_weight: float
    waiting: list[tuple[object, dict, list[float]]] = field(default_factory=list)
    gains: list[tuple[object, float, int]] = field(default_factory=list)
    evs: list[float] = field(default_factory=list)
    added: int = 0

    def offer(self, key: object, states: dict, estimates: list[float]) -> None:
        """A partition's sums: added now if it can be (and then any waiting one that now can), else kept."""
        self.waiting.append((key, states, estimates))
        progress = True
        while progress:
            progress = False
            for item in list(self.waiting):
                if self._try(*item, last_resort=False):
                    self.waiting.remove(item)
                    progress = True

    def finish(self) -> None:
        """Add what still waits (it shares nothing with the rest: at its own reference)."""
        for item in self.waiting:
            self._try(*item, last_resort=True)
        self.waiting = []

    def _try(self, key: object, states: dict, estimates: list[float], last_resort: bool) -> bool:
        if not estimates:  # at the reference already
            self.add(self.cache, states)
            self.added += 1
            return True
        gain, shared = partition_gain(self.cache, states, self.min_weight)
        if shared < MIN_SHARED and self.added and not last_resort:
            return False
        self.add(self.cache, _brighter_states(states, gain))
        self.added += 1
        self.gains.append((key, round(gain, 4), shared))
        self.evs += [e - math.log2(gain) for e in estimates]
        return True

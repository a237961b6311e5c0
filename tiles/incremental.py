"""Incremental bakes for the live service: only the floor texels a change can reach are resolved and smoothed again.

A tile's floor bake is its texture plus the seam smoothing, whose bilateral window reaches ``r`` texels
(:func:`parkingtwin.seams.seam_radius`). :class:`LiveBakes` keeps each tile's last bake (a bounded LRU); a tile
whose last bake it holds is baked again only within ``r`` of the change (given with each bake); the rest of its
texture is the last bake's. A bake reads the worker's own tile states (``live``), under each state's lock and only
the window it needs, not copies of them and not the store: the seam halo reads a neighbour the worker holds from
memory too, one it does not from the store. A change within ``r`` of a border also changes the neighbour's bake
(:func:`parkingtwin.tiles.bake.neighbour_reach`): the worker offers that neighbour too.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable

import torch

from parkingtwin.seams import SeamParams, seam_radius

from .bake import BakedTile
from .build import bake_one
from .grid import TileId
from .state import BakeOffer, FrameLog, TileState
from .store import TileStore

__all__ = ["LiveBakes"]


class LiveBakes:
    """The last bakes of at most ``keep`` tiles (an (N, N, 3) texture and its masks each: about 3 MB on the demo).
    ``live(tile)``: the worker's own state of a tile, or None (then its committed state is read). Thread-safe."""

    def __init__(self, store: TileStore, mode: str = "C", texture: str = "png", keep: int = 32,
                 live: Callable[[TileId], TileState | None] | None = None) -> None:
        self.store, self.mode, self.texture, self.keep = store, mode, texture, keep
        self.live = live or (lambda tile: None)
        self.n = store.floor_n
        self.r = seam_radius(SeamParams(), store.geometry.floor_texel_m)
        self.previous: OrderedDict[TileId, BakedTile] = OrderedDict()
        self.lock = threading.Lock()
        self.incremental = self.whole = 0  # bakes of each kind

    def forget(self, tile: TileId) -> None:
        """The tile was emptied: its last bake no longer holds."""
        with self.lock:
            self.previous.pop(tile, None)

    @staticmethod
    def _read(state: TileState, n: int, ys: slice, xs: slice) -> torch.Tensor:
        with state.lock:
            return state.floor.reshape(-1, n, n)[:, ys, xs].clone()

    def _band(self, tile: TileId, ys: slice, xs: slice) -> torch.Tensor:
        state = self.live(tile)
        if state is None:
            return self.store.load_floor_band(tile, ys, xs)
        return self._read(state, self.n, ys, xs)

    def bake(self, offer: BakeOffer) -> bytes:
        """The tile's GLB (stamped with the offer's version and frames), baked only where ``offer.changed`` says
        where its last bake is kept, in full otherwise."""
        state, t = offer.state, offer.state.tile
        with self.lock:
            previous = self.previous.get(t)
        with state.lock:  # walls and ceiling whole (a few MB); the floor window by window, below
            light = TileState(t, state.floor[:, :0], state.wall.clone(), offer.version, FrameLog(),
                              ceiling=state.ceiling.clone())
        baked, _, glb = bake_one(self.store, t, light, self.mode, self.texture, band=self._band, previous=previous,
                                 changed=offer.changed if previous is not None else None,
                                 own=lambda _, ys, xs: self._read(state, self.n, ys, xs),
                                 stamp=(offer.version, offer.frames))
        with self.lock:
            self.previous[t] = baked
            self.previous.move_to_end(t)
            while len(self.previous) > self.keep:
                self.previous.popitem(last=False)
            if previous is not None:
                self.incremental += 1
            else:
                self.whole += 1
        return glb

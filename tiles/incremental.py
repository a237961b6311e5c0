"""Incremental bakes for the live service: only the floor texels a change can reach are resolved and smoothed again.

A tile's floor bake is its texture plus the seam smoothing, whose bilateral window reaches ``r`` texels
(:func:`parkingtwin.seams.seam_radius`). :class:`LiveBakes` keeps each tile's last bake (a bounded LRU); a tile
whose last bake it holds is baked again only within ``r`` of the change (given with each bake); the rest of its
texture is the last bake's. A bake reads the worker's own tile states (``live``), under each state's lock and only
the window it needs, not copies of them and not the store: the seam halo reads a neighbour the worker holds from
memory too, one it does not from the store. A change within ``r`` of a border also changes the neighbour's bake
(:func:`parkingtwin.tiles.bake.neighbour_reach`), and so does a ceiling change within the ceiling's own radius
(``r_ceiling``; the ceiling, as the floor, around its change), and a wall change within ``r_wall`` columns of
the end of a wall that runs on into the neighbour (:mod:`parkingtwin.tiles.halo`): the worker offers that
neighbour too. A wall change farther from that end but within ``r_wall_infer`` changes only the neighbour's inferred
wall texels: :meth:`LiveBakes.reinfer` leaves them for the next inference, no bake. Such a
bake's GLB is the last one with the changed parts' images swapped in (:class:`LiveBake`: what a texture-only tile
update carries), not a new export of the tile.

The inference of never-seen texels (:func:`parkingtwin.tiles.bake.infer_parts`: most of a bake's time) can be left
for later: ``bake(offer, infer=False)`` shows a changed part's unseen texels with their last inferred colour (or the
prior), and :meth:`LiveBakes.infer`, when the bake thread is idle, infers them and gives the same bake a new label,
a texture-only update of the parts it infers. The result equals the bake that infers at once.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, replace

import torch

from parkingtwin.fusion import ColourMode
from parkingtwin.geometry import Surface
from parkingtwin.seams import SeamParams, seam_radius

from .bake import BakedTile, BakeOptions, bake_tile, changed_parts, infer_parts, texel_states
from .build import bake_one
from .export import encode_texture, part_name
from .glb_bytes import encode_state, glb_stamp, replace_part_images, state_part
from .grid import TileId, tile_key
from .halo import HaloSources, infer_columns
from .state import BakeOffer, Changes, FrameLog, TileState
from .store import TileStore

__all__ = ["LiveBake", "LiveBakes"]


@dataclass(frozen=True)
class LiveBake:
    """A tile's bake as the worker publishes it: its whole GLB and, where only textures changed since the last bake
    of the tile (version ``base``), the changed parts' images (part name -> JPEG or PNG bytes) that are in it."""

    glb: bytes
    textures: dict[str, bytes] | None = None
    base: int = 0


def _copy(sums: torch.Tensor, whole: bool) -> torch.Tensor:
    """A state's (C, M) sums copied whole, or (unchanged: not read) none of them ((C, 0))."""
    return sums.clone() if whole else sums[:, :0]


class LiveBakes:
    """The last bakes of at most ``keep`` tiles and ``keep_mb`` (an (N, N, 3) texture and its masks each: about 3 MB on
    the demo, 5 on ICPARK);
    ``infer``: the never-seen texels inferred (:func:`parkingtwin.tiles.bake.bake_tile`), at once or, by a bake
    that leaves it for later, by :meth:`infer`.
    ``live(tile)``: the worker's own state of a tile, or None (then its committed state is read); ``load(tile)``: the
    state of a tile whose offer's state is gone (evicted; default: the committed one). Thread-safe."""

    def __init__(self, store: TileStore, mode: ColourMode = ColourMode.C, texture: str = "png", keep: int = 4096,
                 live: Callable[[TileId], TileState | None] | None = None, infer: bool = True,
                 load: Callable[[TileId], TileState] | None = None, keep_mb: float = 512.0) -> None:
        self.store, self.mode, self.texture, self.keep, self.with_inference = store, mode, texture, keep, infer
        self.keep_bytes = int(keep_mb * 2**20)
        self.sizes: dict[TileId, int] = {}  # the bytes of each kept bake
        self.live = live or (lambda tile: None)
        self.load = load or (lambda tile: store.load_state(tile))
        self.n = store.floor_n
        self.nc = store.ceiling_n
        self.r = seam_radius(SeamParams(), store.geometry.floor_texel_m)
        self.r_ceiling = seam_radius(SeamParams(), store.geometry.ceiling_texel_m)
        self.r_wall = seam_radius(SeamParams(), store.geometry.wall_texel_m)
        self.r_wall_infer = infer_columns(store)  # (a wall's inference reads farther than its seams)
        self.previous: OrderedDict[TileId, tuple[BakedTile, bytes]] = OrderedDict()  # last bake and its GLB
        self.uninferred: dict[TileId, set[Surface]] = {}  # parts of the last bake whose inference was left for later
        self.device: dict[TileId, torch.device] = {}  # where each tile's state is (and its inference runs)
        self.lock = threading.Lock()
        self.incremental = self.whole = self.inferred = 0  # bakes of each kind

    def nbytes(self) -> int:
        """Bytes of the bakes kept: their textures, texel states, wall samples, the map's drawing and their GLBs."""
        with self.lock:
            return sum(self.sizes.values())

    def forget(self, tile: TileId) -> None:
        """The tile was emptied: its last bake no longer holds."""
        with self.lock:
            self.previous.pop(tile, None)
            self.sizes.pop(tile, None)
            self.uninferred.pop(tile, None)

    @staticmethod
    def _read(state: TileState, n: int, ys: slice, xs: slice) -> torch.Tensor:
        with state.lock:
            return state.floor.reshape(-1, n, n)[:, ys, xs].clone()

    def _band(self, tile: TileId, ys: slice, xs: slice) -> torch.Tensor:
        state = self.live(tile)
        if state is None:
            return self.store.load_band(tile, ys, xs)
        return self._read(state, self.n, ys, xs)

    def _wall_band(self, tile: TileId, span: slice) -> torch.Tensor:
        state = self.live(tile)
        if state is None:
            return self.store.load_band(tile, span, slice(None), part=Surface.WALL)
        with state.lock:
            return state.wall[:, span].clone()

    def _ceiling_band(self, tile: TileId, ys: slice, xs: slice) -> torch.Tensor:
        state = self.live(tile)
        if state is None:
            return self.store.load_band(tile, ys, xs, part=Surface.CEILING)
        with state.lock:
            return state.ceiling.reshape(-1, self.nc, self.nc)[:, ys, xs].clone()

    def _sources(self, own=None) -> HaloSources:
        """The neighbours' sums as the fuse thread holds them (the store's for a tile it does not), and ``own``."""
        return HaloSources({Surface.FLOOR: self._band, Surface.CEILING: self._ceiling_band,
                            Surface.WALL: self._wall_band}, own)

    def _options(self, infer: bool) -> BakeOptions:
        return BakeOptions(self.mode, infer=infer, texture=self.texture)

    def bake(self, offer: BakeOffer, infer: bool = True) -> LiveBake:
        """The tile's bake (stamped with the offer's version and frames): where its last bake is kept, only where
        ``offer.changed`` says, and its GLB is the last one with the changed parts' images swapped in (a
        texture-only update); in full otherwise. ``infer`` false: the inference is left for :meth:`infer`."""
        t, state = offer.tile, offer.state
        if state is None:  # evicted since it was offered: read again
            state = self.load(t)
        changed = offer.changed if offer.changed is not None else Changes.whole(state)
        now = infer and self.with_inference
        with self.lock:
            previous = self.previous.get(t)
        parts = changed_parts(changed if previous is not None else None)
        with state.lock:  # changed walls and ceiling whole (a few MB; the rest is the last bake's); the floor window
            # by window, below
            light = TileState(t, state.floor[:, :0], _copy(state.wall, Surface.WALL in parts), offer.version,
                              FrameLog(), ceiling=_copy(state.ceiling, Surface.CEILING in parts))
        own = lambda ys, xs: self._read(state, self.n, ys, xs)  # noqa: E731
        if previous is None:
            baked, _, glb = bake_one(self.store, t, light, self._sources(own), self._options(now),
                                     stamp=(offer.version, offer.frames))
            out = LiveBake(glb)
        else:
            last, last_glb = previous
            baked = bake_tile(self.store, t, light, self._sources(own), self._options(now), previous=last,
                              changed=changed, stamp=(offer.version, offer.frames))
            textures = self._textures(baked, parts)
            glb = replace_part_images(last_glb, textures, glb_stamp(t, offer.version, offer.frames),
                                      check_states=False)
            out = LiveBake(glb, textures, last.version)
        with self.lock:
            self._keep(t, baked, out.glb)
            self.device[t] = state.floor.device
            if self.with_inference and not now:
                self.uninferred[t] = self.uninferred.get(t, set()) | parts
            if previous is not None:
                self.incremental += 1
            else:
                self.whole += 1
        return out

    def _keep(self, tile: TileId, baked: BakedTile, glb: bytes) -> None:
        """Keep the tile's last bake, forgetting the least recently baked beyond ``keep`` tiles or ``keep_mb`` (the
        newest always kept; under the lock)."""
        self.previous[tile] = (baked, glb)
        self.previous.move_to_end(tile)
        d = baked.drawing
        self.sizes[tile] = len(glb) + baked.wall_rgb.nbytes + baked.wall_state.nbytes + sum(
            t.image.nbytes + t.state.nbytes for t in baked.textures.values()) + (
            0 if d is None else d.image.nbytes + d.kinds.nbytes + d.inner.nbytes)
        while len(self.previous) > 1 and (len(self.previous) > self.keep or sum(self.sizes.values()) > self.keep_bytes):
            gone, _ = self.previous.popitem(last=False)
            self.sizes.pop(gone, None)
            self.uninferred.pop(gone, None)
            self.device.pop(gone, None)

    def reinfer(self, tile: TileId, parts: set[Surface]) -> bool:
        """Leave ``parts`` of the tile's last bake for :meth:`infer` again (what a neighbour's inference reads
        changed, not the tile's own sums); False when no bake of it is kept or nothing is inferred."""
        with self.lock:
            if not self.with_inference or tile not in self.previous:
                return False
            self.uninferred[tile] = self.uninferred.get(tile, set()) | parts
        return True

    def infer(self, tile: TileId, relabel: Callable[[TileId, int], int | None]) -> tuple[int, int, LiveBake] | None:
        """Infer what the tile's last bake left for later: (version, frames, bake), the bake a texture-only update
        of the parts inferred under the label ``relabel(tile, last version)`` gives its content (None from it: the
        content changed since, so its next bake comes instead, and the inference waits for that). None when nothing
        is left to infer."""
        with self.lock:
            previous, parts = self.previous.get(tile), self.uninferred.pop(tile, None)
            device = self.device.get(tile, torch.device("cpu"))
        if previous is None or not parts:
            return None
        last, last_glb = previous
        version = relabel(tile, last.version)
        if version is None:
            with self.lock:
                self.uninferred[tile] = self.uninferred.get(tile, set()) | parts
            return None
        baked = replace(infer_parts(self.store, last, parts, self._sources(), self.mode, device), version=version)
        textures = self._textures(baked, parts)
        glb = replace_part_images(last_glb, textures, glb_stamp(tile, version, baked.frames), check_states=False)
        with self.lock:
            if self.previous.get(tile) is previous:  # (not baked again meanwhile)
                self._keep(tile, baked, glb)
            self.inferred += 1
        return version, baked.frames, LiveBake(glb, textures, last.version)

    def _textures(self, baked: BakedTile, parts: set[Surface]) -> dict[str, bytes]:
        """The images of these ``parts`` and their texel states, encoded as a whole export would."""
        name, out = tile_key(baked.tile), {}
        states = texel_states(baked)
        for surface, texture in baked.textures.items():
            if surface in parts and (surface != Surface.WALL or len(baked.wall_uv)):
                out[part_name(name, surface)] = encode_texture(texture.image, self.texture)
                out[state_part(part_name(name, surface))] = encode_state(states[surface])
        return out

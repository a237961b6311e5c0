"""A tile's fusion state: accumulators for its floor, wall and ceiling samples, its version, and the log of fused
frames."""

from __future__ import annotations

import math
import threading
import weakref
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
import torch

from parkingtwin.fusion import C, accumulate
from parkingtwin.geometry import Surface

from .grid import TileId

__all__ = ["FrameLog", "TileState", "BakeOffer", "Changes", "Observations", "Rect", "Span"]

# one frame's observations of a tile: per surface, (M,) int64 flat texel indices and their (M, C) sums
Observations = Mapping[Surface, tuple[torch.Tensor | None, torch.Tensor | None]]

Rect = tuple[int, int, int, int]  # floor or ceiling texels: rows v0, v1, columns u0, u1 (half-open)
Span = tuple[int, int]  # wall samples start, stop (half-open)


def _union(a: tuple | None, b: tuple | None) -> tuple | None:
    """The smallest rectangle (or span) holding both; None is empty."""
    if a is None or b is None:
        return a if b is None else b
    return tuple(min(x, y) if k % 2 == 0 else max(x, y) for k, (x, y) in enumerate(zip(a, b, strict=True)))


def _extent(index: torch.Tensor) -> Span:
    lo, hi = index.aminmax()
    return int(lo), int(hi) + 1


@dataclass(frozen=True)
class Changes:
    """What of a tile changed since its last bake: the floor and ceiling texels, the wall samples (None: none)."""

    floor: Rect | None = None
    wall: Span | None = None
    ceiling: Rect | None = None

    def of(self, surface: Surface) -> Rect | Span | None:
        """What of ``surface`` changed (None: nothing)."""
        return {Surface.FLOOR: self.floor, Surface.WALL: self.wall, Surface.CEILING: self.ceiling}[surface]

    def __or__(self, other: Changes) -> Changes:
        return Changes(_union(self.floor, other.floor), _union(self.wall, other.wall),
                       _union(self.ceiling, other.ceiling))

    @staticmethod
    def whole(state: TileState) -> Changes:
        """Everything (a tile whose last bake is not known)."""
        n, nc = math.isqrt(state.floor.shape[1]), math.isqrt(state.ceiling.shape[1])
        return Changes((0, n, 0, n), (0, state.wall.shape[1]), (0, nc, 0, nc) if nc else None)


@dataclass
class FrameLog:
    """The frames a tile has fused, as ``robot -> set of seq``; stored as ranges ``[start, stop)`` per robot."""

    frames: dict[str, set[int]] = field(default_factory=dict)

    def __contains__(self, key: tuple[str, int]) -> bool:
        return key[1] in self.frames.get(key[0], ())

    def add(self, robot: str, seq: int) -> None:
        self.frames.setdefault(robot, set()).add(int(seq))

    def __len__(self) -> int:
        return sum(len(s) for s in self.frames.values())

    def overlaps(self, other: "FrameLog") -> int:
        return sum(len(s & other.frames.get(r, set())) for r, s in self.frames.items())

    def union(self, other: "FrameLog") -> "FrameLog":
        robots = set(self.frames) | set(other.frames)
        return FrameLog({r: self.frames.get(r, set()) | other.frames.get(r, set()) for r in robots})

    def to_arrays(self) -> tuple[list[str], np.ndarray]:
        """Robot names and (K, 3) int64 rows (robot index, start, stop)."""
        robots = sorted(self.frames)
        rows = []
        for k, r in enumerate(robots):
            seqs = np.array(sorted(self.frames[r]), np.int64)
            if not len(seqs):
                continue
            breaks = np.flatnonzero(np.diff(seqs) != 1) + 1
            starts = seqs[np.r_[0, breaks]]
            stops = seqs[np.r_[breaks - 1, len(seqs) - 1]] + 1
            rows += [(k, a, b) for a, b in zip(starts, stops, strict=False)]
        return robots, np.array(rows, np.int64).reshape(-1, 3)

    @staticmethod
    def from_arrays(robots: list[str], rows: np.ndarray) -> "FrameLog":
        log = FrameLog()
        for k, a, b in np.asarray(rows).reshape(-1, 3):
            log.frames.setdefault(robots[int(k)], set()).update(range(int(a), int(b)))
        return log


def _rect(index: torch.Tensor | None, n: int) -> Rect | None:
    """The rows and columns (v0, v1, u0, u1) of flat texel indices into an (n, n) grid; None for none."""
    if index is None or not len(index):
        return None
    lo, hi = _extent(index)  # the rows lo // n to (hi - 1) // n; the columns need their own extremes
    u0, u1 = _extent(index % n)
    return lo // n, (hi - 1) // n + 1, u0, u1


def _changes(n: int, nc: int, floor_index: torch.Tensor | None, wall_index: torch.Tensor | None,
             ceiling_index: torch.Tensor | None) -> Changes:
    """The extents of one frame's observations of a tile (texels of an (n, n) floor and an (nc, nc) ceiling)."""
    wall = _extent(wall_index) if wall_index is not None and len(wall_index) else None
    return Changes(_rect(floor_index, n), wall, _rect(ceiling_index, nc))


@dataclass
class TileState:
    """Accumulators of one tile on the compute device.

    floor: (C, N * N) float32, texel ``[v, u]`` at column ``v * N + u``. wall: (C, M) float32 in the order of
    :func:`parkingtwin.geometry.samples.wall_positions`. ceiling: (C, Nc * Nc) float32 as ``floor`` (Nc = 0: no
    ceiling). version: the label of the content (0: none); a bake or a commit labels changed content anew
    (:meth:`label`), so a label names one content. committed: the store's version this content descends from (the
    fence of its next commit). dirty: changed since labelled; unsaved: changed since last handed to a commit.
    """

    tile: TileId
    floor: torch.Tensor
    wall: torch.Tensor
    version: int = 0
    log: FrameLog = field(default_factory=FrameLog)
    dirty: bool = False
    ceiling: torch.Tensor = field(default_factory=lambda: torch.zeros((C, 0)))
    committed: int = 0
    unsaved: bool = False
    changed: Changes = field(default_factory=Changes)  # since :meth:`take_changed`
    # a snapshot's (ownership, epoch): the fence it was taken under, and is committed under (tiles/committer.py)
    fence: tuple[str, int] | None = None
    # held by the one thread that fuses into the state while it writes, and by a bake while it reads
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    @staticmethod
    def empty(tile: TileId, n_floor: int, n_wall: int, device: torch.device | str = "cpu",
              n_ceiling: int = 0) -> "TileState":
        return TileState(tile, torch.zeros((C, n_floor), device=device), torch.zeros((C, n_wall), device=device),
                         ceiling=torch.zeros((C, n_ceiling), device=device))

    @property
    def nbytes(self) -> int:
        return sum(a.numel() * a.element_size() for a in (self.floor, self.wall, self.ceiling))

    @property
    def frames(self) -> int:
        return len(self.log)

    def snapshot(self) -> "TileState":
        """An independent copy (tensors cloned), for a writer in another thread while this state keeps fusing."""
        log = FrameLog({r: set(s) for r, s in self.log.frames.items()})
        return TileState(self.tile, self.floor.clone(), self.wall.clone(), self.version, log, self.dirty,
                         self.ceiling.clone(), self.committed, self.unsaved, self.changed)

    def take_changed(self) -> Changes:
        """What changed since the last call, and forget it."""
        got, self.changed = self.changed, Changes()
        return got

    def label(self) -> int:
        """The content's label: a new one (the next above the last label and the committed version) when it changed
        since it was last labelled."""
        if self.dirty or self.version <= self.committed and self.unsaved:
            self.version = max(self.version, self.committed) + 1
            self.dirty = False
        return self.version

    def commit_label(self) -> int:
        """The label a commit writes: :meth:`label`, but always above the committed version (a state written again
        unchanged, by a merge or a batch, is still a new version)."""
        if self.version <= self.committed:
            self.dirty = True
        return self.label()

    def part(self, surface: Surface) -> torch.Tensor:
        """The (C, K) accumulators of ``surface`` (FLOOR, WALL or CEILING)."""
        return {Surface.FLOOR: self.floor, Surface.WALL: self.wall, Surface.CEILING: self.ceiling}[surface]

    def fuse(self, robot: str, seq: int, obs: Observations | None = None) -> bool:
        """Add one frame's observations ``obs``: per surface, (M,) int64 flat texel indices and their (M, C) sums
        (``fusion.observation_sums``); a surface left out (or None) saw nothing. A frame this tile has fused already
        changes nothing (returns False)."""
        if (robot, seq) in self.log:
            return False
        obs = obs or {}
        index = {s: i for s, (i, _) in obs.items() if i is not None and len(i)}
        for surface, i in index.items():
            accumulate(self.part(surface), i, obs[surface][1])
        self.changed = self.changed | _changes(math.isqrt(self.floor.shape[1]), math.isqrt(self.ceiling.shape[1]),
                                               index.get(Surface.FLOOR), index.get(Surface.WALL),
                                               index.get(Surface.CEILING))
        self.log.add(robot, seq)
        self.dirty = self.unsaved = True
        return True

    def add(self, other: "TileState") -> None:
        """Merge another state of the same tile by adding its sums (the frame sets must be disjoint)."""
        shared = self.log.overlaps(other.log)
        if shared:
            raise ValueError(f"tile {self.tile}: {shared} frames are in both states; adding would count them twice")
        self.floor += other.floor.to(self.floor.device)
        self.wall += other.wall.to(self.wall.device)
        self.ceiling += other.ceiling.to(self.ceiling.device)
        self.log = self.log.union(other.log)
        self.dirty = self.unsaved = True
        self.changed = Changes.whole(self)


@dataclass(frozen=True)
class BakeOffer:
    """A tile to bake: the ``version`` and ``frames`` it was labelled with, what ``changed`` since the last offer (None:
    everything), and
    its state, held weakly (``ref()``: the state, or None once nothing else holds it): an offer waiting for its bake
    does not keep a tile the cache evicted meanwhile in memory (on the whole floor, offers waiting behind a long bake
    round held 2.4 GB of evicted states). A bake whose state is gone reads the tile again as the cache would."""

    tile: TileId
    version: int
    frames: int
    changed: Changes | None
    ref: Callable[[], TileState | None] = lambda: None

    @staticmethod
    def of(state: TileState, version: int, changed: Changes) -> BakeOffer:
        """An offer of the live ``state`` (held weakly), labelled ``version``."""
        return BakeOffer(state.tile, version, state.frames, changed, weakref.ref(state))

    @property
    def state(self) -> TileState | None:
        return self.ref()

"""A tile's fusion state: accumulators for its floor, wall and ceiling samples, its version, and the log of fused
frames."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from parkingtwin.fusion import C, accumulate

from .grid import TileId

__all__ = ["FrameLog", "TileState"]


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


@dataclass
class TileState:
    """Accumulators of one tile on the compute device.

    floor: (C, N * N) float32, texel ``[v, u]`` at column ``v * N + u``. wall: (C, M) float32 in the order of
    :func:`parkingtwin.geometry.samples.wall_positions`. ceiling: (C, Nc * Nc) float32 as ``floor`` (Nc = 0: no
    ceiling). version: the last committed version (0: none).
    """

    tile: TileId
    floor: torch.Tensor
    wall: torch.Tensor
    version: int = 0
    log: FrameLog = field(default_factory=FrameLog)
    dirty: bool = False
    ceiling: torch.Tensor = field(default_factory=lambda: torch.zeros((C, 0)))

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
                         self.ceiling.clone())

    def fuse(
        self,
        robot: str,
        seq: int,
        floor_index: torch.Tensor | None = None,
        floor_sums: torch.Tensor | None = None,
        wall_index: torch.Tensor | None = None,
        wall_sums: torch.Tensor | None = None,
        ceiling_index: torch.Tensor | None = None,
        ceiling_sums: torch.Tensor | None = None,
    ) -> bool:
        """Add one frame's observations; a frame this tile has fused already changes nothing (returns False).

        Args:
            floor_index: (M,) int64 flat floor texel indices; floor_sums: (M, C) from ``fusion.observation_sums``.
            wall_index, wall_sums; ceiling_index, ceiling_sums: the same for wall and ceiling texels.
        """
        if (robot, seq) in self.log:
            return False
        for acc, index, sums in ((self.floor, floor_index, floor_sums), (self.wall, wall_index, wall_sums),
                                 (self.ceiling, ceiling_index, ceiling_sums)):
            if index is not None and len(index):
                accumulate(acc, index, sums)
        self.log.add(robot, seq)
        self.dirty = True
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
        self.dirty = True

"""What the tile store keeps beside the tiles' states: the spaces' occupancy, each tile's baked GLB (one per
committed version) and the tileset's level-of-detail nodes. :class:`Artefacts` is the part of ``TileStore`` that
reads and writes them; each write is one atomic pointer update after its bytes, so a reader never finds a pointer
without bytes."""

from __future__ import annotations

import time

import numpy as np
import zarr

from .grid import TileId, tile_key

__all__ = ["SHOWN_KEY", "Artefacts"]

SHOWN_KEY = "shown_exposure"  # the store's attribute: the exposure its bakes show the twin at, and its histogram


class Artefacts:
    """For a store that sets ``root`` and defines ``check_present``, ``check_fence``, ``tiles`` and ``state_info``."""

    root: zarr.Group

    # -- occupancy ------------------------------------------------------------------------------------------------
    def write_occupancy(self, snapshot: dict, changes: list[dict], history: list | None = None,
                        keep: int = 10000) -> None:
        """The spaces' occupancy (``parkingtwin.occupancy``), the newest ``keep`` changes and, from offline runs, the
        spaces each frame observed (for scoring): one atomic write."""
        extra = {} if history is None else {"history": history}
        self.check_present()
        self.root.require_group("occupancy").attrs.update({"spaces": snapshot, "changes": changes[-keep:],
                                                           "written": time.time(), **extra})

    def read_occupancy(self) -> tuple[dict, list[dict]]:
        try:
            a = self.root["occupancy"].attrs.asdict()
        except KeyError:
            return {}, []
        return a.get("spaces", {}), a.get("changes", [])

    # -- baked tiles ------------------------------------------------------------------------------------------
    def baked_version(self, tile: TileId) -> int:
        return int(self._baked_info(tile).get("version", 0))

    def _baked_info(self, tile: TileId) -> dict:
        try:
            return self.root[f"baked/{tile_key(tile)}"].attrs.asdict()
        except KeyError:
            return {}

    def shown_ev(self) -> float:
        """The exposure the store's bakes show its twin at now (:mod:`parkingtwin.tiles.shown_exposure`)."""
        return float(self.attrs.get(SHOWN_KEY, {}).get("ev", 0.0))

    def write_baked(self, tile: TileId, version: int, glb: bytes, fence: tuple[str, int] | None = None) -> None:
        """Store a tile's GLB for ``version``, then point the tile at it (the same commit as the state). ``fence``:
        the (ownership, epoch) the writer holds; a writer fenced off (a newer epoch exists) is refused, ``Fenced``,
        as its commits are."""
        self.check_present()
        self.check_fence(tile_key(tile), fence)
        g = self.root.require_group(f"baked/{tile_key(tile)}")
        old = int(g.attrs.get("version", 0))
        data = np.frombuffer(glb, np.uint8)
        g.create_array(f"v{version}", data=data, chunks=(max(len(data), 1),), overwrite=True)
        g.attrs.update({"version": version, "bytes": len(data), "shown_ev": self.shown_ev()})
        if old and old != version and f"v{old}" in g:
            del g[f"v{old}"]

    def delete_baked(self, tile: TileId) -> None:
        """Forget a tile's bakes (its version pointer first, so a reader never finds a pointer without bytes)."""
        key = f"baked/{tile_key(tile)}"
        if key in self.root:
            self.root[key].attrs.update({"version": 0, "bytes": 0})
            del self.root[key]

    def read_baked(self, tile: TileId) -> tuple[int, bytes] | None:
        """(version, GLB bytes) of the tile's newest bake, or None."""
        version = self.baked_version(tile)
        if not version:
            return None
        return version, self.root[f"baked/{tile_key(tile)}/v{version}"][:].tobytes()

    # -- levels of detail -------------------------------------------------------------------------------------
    def lod_attrs(self, key: str) -> dict:
        """A level-of-detail node's attrs (version, sources, texel_m), or {} when it was never built."""
        try:
            return self.root[f"lod/{key}"].attrs.asdict()
        except KeyError:
            return {}

    def write_lod(self, key: str, glb: bytes, attrs: dict) -> None:
        """Store a level-of-detail node's GLB; its attrs go last, so a reader that finds them finds the bytes."""
        data = np.frombuffer(glb, np.uint8)
        a = self.root.require_group("lod").create_array(key, data=data, chunks=(max(len(data), 1),), overwrite=True)
        a.attrs.update({**attrs, "bytes": len(data)})

    def read_lod(self, key: str) -> bytes:
        return self.root[f"lod/{key}"][:].tobytes()

    def dirty_tiles(self) -> list[TileId]:
        """Tiles whose bake is not of their committed state (older, or a live bake never committed), or was shown at
        another exposure than the store's now."""
        ev, out = self.shown_ev(), []
        for t in self.tiles:
            baked = self._baked_info(t)
            if int(self.state_info(t).get("version", 0)) != int(baked.get("version", 0)) or (
                    baked and float(baked.get("shown_ev", 0.0)) != ev):
                out.append(t)
        return out

"""The tile store's static twin, read side: the geometry parameters it was built with, each tile's mesh, samples,
wall layout and TSDF, and the map's plan (spaces, lanes, markings). Written once by
:meth:`parkingtwin.tiles.store.TileStore.create`; :class:`StaticLayout` is the part of ``TileStore`` that reads it.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import numpy as np
import shapely
import shapely.geometry
import zarr

from parkingtwin.errors import InputError
from parkingtwin.geometry import TileMesh, TileSamples
from parkingtwin.geometry.samples import wall_layout
from parkingtwin.params import GeometryParams

from .grid import TileGrid, TileId, parse_tile_key, tile_key

__all__ = ["MESH_ARRAYS", "StaticLayout"]

# the static twin's mesh arrays, every tile's concatenated (geometry/<name>): vertices, faces, each face's surface
# code, and the wall segments
MESH_ARRAYS = ("vertices", "faces", "surface", "walls")


class StaticLayout:
    """Reads of the static twin, for a store that sets ``root`` (the zarr group), ``attrs``, ``grid`` and
    ``_index`` (tile -> its row of ``geometry/tile_index``)."""

    root: zarr.Group
    attrs: dict[str, Any]
    grid: TileGrid
    _index: dict[TileId, np.ndarray]

    # -- the static twin's layout -----------------------------------------------------------------------------
    @functools.cached_property
    def geometry(self) -> GeometryParams:
        """The geometry parameters the store was built with (typed; a key a store predates takes its default)."""
        given = self.attrs["params"]["geometry"]
        return GeometryParams(**{f.name: given[f.name] for f in dataclasses.fields(GeometryParams) if f.name in given})

    def texels(self, spacing_m: float) -> int:
        """Texels per tile side at ``spacing_m`` (the one place the store's per-tile raster sizes come from)."""
        return int(round(self.grid.size_m / spacing_m))

    @property
    def floor_n(self) -> int:
        return self.texels(self.geometry.floor_texel_m)

    @functools.cached_property
    def ceiling_n(self) -> int:
        """Ceiling texels per tile side (0: the twin has no ceiling, as stores built before it)."""
        if "ceiling_mask" not in self.root["geometry"]:
            return 0
        return self.texels(self.geometry.ceiling_texel_m)

    @functools.cached_property
    def _wall_counts(self) -> dict[TileId, int]:
        g = self.geometry
        cols, rows = wall_layout(self.root["geometry/walls"][:].reshape(-1, 2, 2), g.wall_texel_m, g.storey_height_m)
        return {t: int(cols[r[6]:r[7]].sum()) * rows for t, r in self._index.items()}

    def wall_count(self, tile: TileId) -> int:
        """Number of wall samples of a tile (the length of its wall accumulators)."""
        return self._wall_counts[tile]

    # -- reading ----------------------------------------------------------------------------------------------
    @property
    def tiles(self) -> list[TileId]:
        return sorted(self._index)

    def _check(self, tile: TileId) -> np.ndarray:
        if tile not in self._index:
            raise InputError(tile_key(tile), "no such tile in the store", f"{len(self._index)} tiles exist")
        return self._index[tile]

    @functools.cached_property
    def _mesh_arrays(self) -> tuple[np.ndarray, ...]:
        """All tiles' vertices, faces, surfaces and walls, read once (kilobytes per tile; reading them tile by tile
        cost 4 s on ICPARK's 237)."""
        g = self.root["geometry"]
        return tuple(np.asarray(g[name][:]) for name in MESH_ARRAYS)

    def mesh(self, tile: TileId | str) -> TileMesh:
        tile = parse_tile_key(tile) if isinstance(tile, str) else tile
        _, _, v0, v1, f0, f1, w0, w1 = self._check(tile)
        v, f, surface, walls = self._mesh_arrays
        return TileMesh(v[v0:v1], f[f0:f1], surface[f0:f1], walls[w0:w1].reshape(-1, 2, 2))

    def wall_layout(self, tile: TileId) -> tuple[np.ndarray, np.ndarray, int]:
        """A tile's wall segments (W, 2, 2), texel columns per segment (W,) and texel rows (the walls' part of
        :meth:`samples`, without reading the floor and ceiling masks)."""
        w0, w1 = self._check(tile)[6:8]
        walls = self._mesh_arrays[3][w0:w1].reshape(-1, 2, 2)
        cols, rows = wall_layout(walls, self.geometry.wall_texel_m, self.geometry.storey_height_m)
        return walls, cols, rows

    def samples(self, tile: TileId | str) -> TileSamples:
        """The tile's floor, wall and ceiling samples (static: the last 64 read are kept)."""
        tile = parse_tile_key(tile) if isinstance(tile, str) else tile
        return self._samples(tile)

    @functools.lru_cache(maxsize=64)  # noqa: B019 (a store lives as long as its process; masks are 640 KB a tile)
    def _samples(self, tile: TileId) -> TileSamples:
        _, _, _, _, _, _, w0, w1 = self._check(tile)
        g, S, N = self.geometry, self.grid.size_m, self.floor_n
        i, j = tile
        mask = self.root["geometry/floor_mask"][j * N:(j + 1) * N, i * N:(i + 1) * N]
        walls = self._mesh_arrays[3][w0:w1].reshape(-1, 2, 2)
        cols, rows = wall_layout(walls, g.wall_texel_m, g.storey_height_m)
        nc = self.ceiling_n
        ceiling = (self.root["geometry/ceiling_mask"][j * nc:(j + 1) * nc, i * nc:(i + 1) * nc] if nc
                   else np.zeros((0, 0), bool))
        return TileSamples((i * S, j * S), g.floor_texel_m, mask, walls, cols, rows, g.storey_height_m,
                           g.ceiling_texel_m if nc else 0.0, ceiling)

    def tsdf(self, tile: TileId) -> np.ndarray:
        """(T, T) float32 metres, row along +y."""
        self._check(tile)
        T = self.texels(self.geometry.voxel_m)
        i, j = tile
        return self.root["geometry/tsdf"][j * T:(j + 1) * T, i * T:(i + 1) * T]

    def spaces(self) -> list[dict]:
        return self.root["plan"].attrs["spaces"]

    @functools.cached_property
    def _plan_geometry(self) -> tuple[list, list]:
        a = self.root["plan"].attrs
        spaces = [shapely.Polygon(s["polygon"]) for s in a["spaces"]]
        marks = [shapely.LineString(lane) for lane in a["lanes"] if len(lane) >= 2]
        marks += [shapely.geometry.shape(m["geometry"]) for m in a.get("markings", [])]
        return spaces, marks

    def plan_geometry(self) -> tuple[list, list]:
        """(space polygons, lane lines and markings) as shapely geometry in world metres."""
        return self._plan_geometry

"""The tile grid and the tile store (zarr): ids, bounds, frustum queries, export and assembly."""

from .grid import TileGrid, TileId, parse_tile_key, tile_key

__all__ = ["TileGrid", "TileId", "parse_tile_key", "tile_key"]

"""Merging two stores of the same lot: accumulators are sums, so the merge is an addition, tile by tile."""

from __future__ import annotations

from parkingtwin.errors import InputError

from .store import TileStore

__all__ = ["merge_into"]


def merge_into(target: TileStore, other: TileStore) -> int:
    """Add ``other``'s fusion state into ``target`` (same map and parameters; disjoint frames). Returns tiles
    changed."""
    for key in ("map", "params", "grid"):
        a, b = target.attrs[key], other.attrs[key]
        if key == "map":
            a, b = a.get("sha256"), b.get("sha256")
        if a != b:
            raise InputError(other.path, f"is not a store of the same lot ({key} differs from {target.path})")
    tiles = [t for t in other.tiles if other.state_info(t)]
    clash = {}  # every tile checked before any is written: a refused merge leaves the target as it was
    for tile in tiles:
        shared = target.load_state(tile).log.overlaps(other.load_state(tile).log)
        if shared:
            clash[tile] = shared
    if clash:
        robots = sorted(
            {r for t in clash for r in other.load_state(t).log.frames if r in target.load_state(t).log.frames}
        )
        first = next(iter(clash))
        raise InputError(
            other.path,
            f"{sum(clash.values())} tile-frames of robot {', '.join(robots)} are in both stores "
            f"({len(clash)} tiles, e.g. {first[0]}_{first[1]}): merging would count them twice",
            "merge stores of disjoint frames; reconstruct each sequence with its own --robot name",
        )
    for tile in tiles:
        with target.lock(tile):
            state = target.load_state(tile)
            state.add(other.load_state(tile))
            target.commit_state(state)
    return len(tiles)

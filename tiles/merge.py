"""Merging two stores of the same lot: accumulators are sums, so the merge is an addition, tile by tile."""

from __future__ import annotations

from parkingtwin.errors import InputError
from .store import TileStore

__all__ = ["merge_into"]


def merge_into(target: TileStore, other: TileStore) -> int:
    """Add ``other``'s fusion state into ``target`` (same map and parameters; disjoint frames). Returns tiles changed."""
    for key in ("map", "params", "grid"):
        a, b = target.attrs[key], other.attrs[key]
        if key == "map":
            a, b = a.get("sha256"), b.get("sha256")
        if a != b:
            raise InputError(other.path, f"is not a store of the same lot ({key} differs from {target.path})")
    changed = 0
    for tile in other.tiles:
        if not other.state_info(tile):
            continue
        with target.lock(tile):
            state = target.load_state(tile)
            state.add(other.load_state(tile))
            target.commit_state(state)
        changed += 1
    return changed

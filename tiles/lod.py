"""Levels of detail over the tile grid: a quadtree whose leaves are the tiles and whose parents merge their children.

A node ``(level, i, j)`` covers the leaf tiles ``[i 2^level, (i+1) 2^level) x [j 2^level, (j+1) 2^level)``; level 0
is a tile. A parent's content is one GLB of its children's content (:mod:`parkingtwin.tiles.lod_merge`): floors and
ceilings one mosaic each at half the resolution, their faces merged; walls in one atlas of at most ``max_px`` a side;
structure merged plane by plane, parts narrower than the level's geometric error dropped; so that a node costs about
what a leaf costs however much floor it covers. Everything here works on GLB bytes (y-up, as the tiles are baked),
so a parent is rebuilt from its children alone.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from tqdm import tqdm

from .lod_merge import merge_glbs, pack_shelves

__all__ = ["GE_PER_TEXEL", "DirNodes", "LodNode", "NodeCache", "NodeInfo", "merge_glbs", "pack_shelves", "quadtree",
           "tree_depth", "update_tree"]

# A parent's geometricError is this many times its texel size: at a viewer's default maximum screen-space error of
# 16 px (CesiumJS, Cesium for Unreal/Unity) no texel of a coarser level is drawn larger than 2 px.
GE_PER_TEXEL = 8.0


@dataclass(frozen=True, order=True)
class LodNode:
    """One quadtree node: ``level`` 0 is a leaf tile ``(i, j)``; a parent at ``level`` covers 2^level tiles a side."""

    level: int
    i: int
    j: int

    @property
    def key(self) -> str:
        return f"{self.level}_{self.i}_{self.j}"

    def parent(self) -> LodNode:
        return LodNode(self.level + 1, self.i >> 1, self.j >> 1)

    def bounds(self, size_m: float) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) world metres of the floor the node covers (tiles of ``size_m``)."""
        s = size_m * (1 << self.level)
        return self.i * s, self.j * s, (self.i + 1) * s, (self.j + 1) * s


def tree_depth(ni: int, nj: int) -> int:
    """Levels above the leaves for a grid of ni x nj tiles: the root is one node that covers them all."""
    return max(0, math.ceil(math.log2(max(ni, nj, 1))))


def quadtree(tiles: list[tuple[int, int]], depth: int) -> dict[LodNode, list[LodNode]]:
    """Every node that covers at least one of ``tiles``, with its children (leaves have none), root last."""
    children: dict[LodNode, list[LodNode]] = {LodNode(0, i, j): [] for i, j in tiles}
    level = sorted(children)
    for _ in range(depth):
        up: dict[LodNode, list[LodNode]] = {}
        for node in level:
            up.setdefault(node.parent(), []).append(node)
        children.update(up)
        level = sorted(up)
    return children


@dataclass(frozen=True)
class NodeInfo:
    """A node of the built tree: its content's version, texel size (metres) and whether this run rebuilt it."""

    version: int
    texel_m: float
    built: bool


class NodeCache(Protocol):
    """Where built nodes are kept between runs: attrs (version, sources, texel_m) and GLB bytes by node key."""

    def attrs(self, key: str) -> dict: ...

    def read(self, key: str) -> bytes: ...

    def write(self, key: str, glb: bytes, attrs: dict) -> None: ...


class DirNodes:
    """A :class:`NodeCache` in a directory: ``<key>.glb`` and ``<key>.json`` (the JSON last: it is the commit)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)

    def attrs(self, key: str) -> dict:
        try:
            return json.loads((self.path / f"{key}.json").read_text())
        except (OSError, ValueError):
            return {}

    def read(self, key: str) -> bytes:
        return (self.path / f"{key}.glb").read_bytes()

    def write(self, key: str, glb: bytes, attrs: dict) -> None:
        (self.path / f"{key}.glb").write_bytes(glb)
        (self.path / f"{key}.json").write_text(json.dumps(attrs))


Leaf = Callable[[tuple[int, int]], tuple[int, bytes, bool]]  # tile -> (version, GLB, built by this call)


def update_tree(tiles: list[tuple[int, int]], depth: int, leaf: Leaf, cache: NodeCache, leaf_texel_m: float,
                max_px: int = 2048, progress: bool = False
                ) -> tuple[dict[LodNode, list[LodNode]], dict[LodNode, NodeInfo], dict[LodNode, bytes]]:
    """Bring a level-of-detail tree up to date with its leaves; rebuild only parents whose children changed.

    Returns the tree (node -> children), each node's :class:`NodeInfo`, and the content of the nodes built now."""
    tree = quadtree(tiles, depth)
    info: dict[LodNode, NodeInfo] = {}
    fresh: dict[LodNode, bytes] = {}
    leaves: dict[LodNode, bytes] = {}
    for node in tqdm(sorted(tree), desc="levels of detail", unit="node", disable=not progress, leave=False):
        if node.level == 0:
            version, glb, built = leaf((node.i, node.j))
            info[node], leaves[node] = NodeInfo(version, leaf_texel_m, built), glb
            if built:
                fresh[node] = glb
            continue
        kids = sorted(tree[node])
        sources = {k.key: info[k].version for k in kids}
        old = cache.attrs(node.key)
        if old.get("sources") == sources:
            info[node] = NodeInfo(int(old["version"]), float(old["texel_m"]), False)
            continue
        version = int(old.get("version", 0)) + 1
        glbs = [fresh.get(k) or leaves.get(k) or cache.read(k.key) for k in kids]
        child_texel = max(info[k].texel_m for k in kids)
        # what this level may drop: parts narrower than its geometric error (its texel at least doubles)
        glb, factor = merge_glbs(glbs, max_px, extras={"parkingtwin": {"node": node.key, "version": version}},
                                 min_width_m=GE_PER_TEXEL * 2 * child_texel)
        texel = child_texel * factor
        cache.write(node.key, glb, {"version": version, "sources": sources, "texel_m": texel})
        info[node], fresh[node] = NodeInfo(version, texel, True), glb
        for k in kids:  # a level is built before the next: children's bytes are needed once
            leaves.pop(k, None)
    return tree, info, fresh

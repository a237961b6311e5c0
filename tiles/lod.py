"""Levels of detail over the tile grid: a quadtree whose leaves are the tiles and whose parents merge their children.

A node ``(level, i, j)`` covers the leaf tiles ``[i 2^level, (i+1) 2^level) x [j 2^level, (j+1) 2^level)``; level 0
is a tile. A parent's content is one GLB of its children's content: their geometry unchanged (the static twin is
small: ICPARK's whole floor is 55 k faces) and their textures halved and packed into one atlas of at most
``max_px`` a side, so that a node costs about what a leaf costs however much floor it covers. Everything here works
on GLB bytes (y-up, as the tiles are baked), so a parent is rebuilt from its children alone.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import trimesh
from PIL import Image
from tqdm import tqdm

__all__ = ["DirNodes", "LodNode", "NodeCache", "NodeInfo", "merge_glbs", "pack_shelves", "quadtree", "tree_depth",
           "update_tree"]

PAD_PX = 2  # texels of edge repeated around each packed image, so filtering at a sub-image's border stays inside it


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


def pack_shelves(sizes: list[tuple[int, int]], pad: int = PAD_PX) -> tuple[np.ndarray, int, int]:
    """Shelf-pack images of (h, w) pixels, each with ``pad`` pixels around it. Returns (N, 2) top-left (row, col)
    of each image's own pixels, and the atlas's height and width."""
    if not sizes:
        return np.zeros((0, 2), int), 0, 0
    hw = np.asarray(sizes, int) + 2 * pad
    width = max(int(hw[:, 1].max()), math.ceil(math.sqrt(float((hw[:, 0] * hw[:, 1]).sum())) * 1.15))
    at = np.zeros((len(sizes), 2), int)
    x = y = shelf = 0
    for k in np.argsort(-hw[:, 0], kind="stable"):  # tallest first: each shelf's height is its first image's
        if x + hw[k, 1] > width:
            x, y, shelf = 0, y + shelf, 0
        at[k] = (y + pad, x + pad)
        x, shelf = x + hw[k, 1], max(shelf, int(hw[k, 0]))
    return at, y + shelf, width


def _parts(glb: bytes) -> tuple[list[tuple[trimesh.Trimesh, Image.Image]], list[trimesh.Trimesh]]:
    """A GLB's meshes, in its own (y-up) frame: (textured mesh, its base colour image) pairs, and the rest."""
    scene = trimesh.load(io.BytesIO(glb), file_type="glb", force="scene", process=False)
    textured, plain = [], []
    for m in scene.dump():
        image = getattr(getattr(m.visual, "material", None), "baseColorTexture", None)
        uv = getattr(m.visual, "uv", None)
        if image is not None and uv is not None and len(uv) == len(m.vertices):
            textured.append((m, image.convert("RGB")))
        elif len(m.faces):
            plain.append(m)
    return textured, plain


def _shrink(image: Image.Image, factor: float) -> np.ndarray:
    h, w = max(1, round(image.height / factor)), max(1, round(image.width / factor))
    return np.asarray(image.resize((w, h), Image.Resampling.BOX))


def _vertex_rgba(m: trimesh.Trimesh) -> np.ndarray:
    c = getattr(m.visual, "vertex_colors", None)
    if c is None or len(c) != len(m.vertices):
        return np.full((len(m.vertices), 4), 160, np.uint8)
    return np.asarray(c, np.uint8)


def merge_glbs(glbs: list[bytes], max_px: int = 2048, texture: str = "jpeg",
               extras: dict | None = None) -> tuple[bytes, float]:
    """One coarser GLB of several: geometry kept, textures shrunk by at least 2 and packed into one atlas of at most
    ``max_px`` a side. Returns the GLB and the factor the textures shrank by (2, or more where the atlas bound bit).
    """
    textured, plain = [], []
    for glb in glbs:
        t, p = _parts(glb)
        textured += t
        plain += p
    factor = 2.0
    images = [_shrink(img, factor) for _, img in textured]
    at, h, w = pack_shelves([a.shape[:2] for a in images])
    for _ in range(8):  # shrink more where the bound bites (the padding does not shrink: a few rounds)
        if max(h, w) <= max_px:
            break
        factor *= max(h, w) / max_px * 1.02
        images = [_shrink(img, factor) for _, img in textured]
        at, h, w = pack_shelves([a.shape[:2] for a in images])
    parts = []
    if textured:
        atlas = np.zeros((h, w, 3), np.uint8)
        vs, fs, uvs, n = [], [], [], 0
        for (m, _), a, (r, c) in zip(textured, images, at, strict=False):
            atlas[r - PAD_PX: r + a.shape[0] + PAD_PX, c - PAD_PX: c + a.shape[1] + PAD_PX] = np.pad(
                a, ((PAD_PX, PAD_PX), (PAD_PX, PAD_PX), (0, 0)), mode="edge")
            uv = np.clip(np.asarray(m.visual.uv, float), 0.0, 1.0)  # trimesh's uv: v up from the image's bottom
            uvs.append(
                np.column_stack([(c + uv[:, 0] * a.shape[1]) / w, 1.0 - (r + (1.0 - uv[:, 1]) * a.shape[0]) / h])
            )
            vs.append(np.asarray(m.vertices))
            fs.append(np.asarray(m.faces) + n)
            n += len(m.vertices)
        img = Image.fromarray(atlas)
        if texture == "jpeg":
            img.format = "JPEG"
        material = trimesh.visual.material.PBRMaterial(baseColorTexture=img, metallicFactor=0.0, roughnessFactor=0.9,
                                                       doubleSided=False)
        parts.append(trimesh.Trimesh(np.concatenate(vs), np.concatenate(fs), process=False,
                                     visual=trimesh.visual.TextureVisuals(uv=np.concatenate(uvs), material=material)))
    if plain:
        offsets = np.cumsum([0] + [len(m.vertices) for m in plain])
        parts.append(trimesh.Trimesh(np.concatenate([m.vertices for m in plain]),
                                     np.concatenate([m.faces + o for m, o in zip(plain, offsets, strict=False)]),
                                     vertex_colors=np.concatenate([_vertex_rgba(m) for m in plain]), process=False))
    scene = trimesh.Scene()
    for k, m in enumerate(parts):
        scene.add_geometry(m, geom_name=("textured", "structure")[k if textured else 1])
    if extras:
        scene.metadata.update(extras)
    return scene.export(file_type="glb"), factor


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
        glb, factor = merge_glbs(glbs, max_px, extras={"parkingtwin": {"node": node.key, "version": version}})
        texel = max(info[k].texel_m for k in kids) * factor
        cache.write(node.key, glb, {"version": version, "sources": sources, "texel_m": texel})
        info[node], fresh[node] = NodeInfo(version, texel, True), glb
        for k in kids:  # a level is built before the next: children's bytes are needed once
            leaves.pop(k, None)
    return tree, info, fresh

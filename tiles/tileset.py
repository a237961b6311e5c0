"""A store as a 3D Tiles 1.1 tileset with levels of detail, placed on the Earth where the map says where it is.

The tileset is the quadtree of :mod:`parkingtwin.tiles.lod`: leaves are the tiles' GLBs (their current bake, or the
map's drawing where no frame reached them), parents merge four children at half the texture resolution, refine
``REPLACE``. Parents (and leaves that have no current bake) are kept in the store under ``lod/``, each with the
child versions it was built from, so an update rebuilds only the path from a changed tile to the root, and a second
export writes only the files whose node version changed. A node's file name carries its version
(``tiles/3_4_v7.glb``, ``lod/2_0_1_v3.glb``), so the URIs resolve as files (an engine loading from disk, an archive,
CesiumGS's validator) and over HTTP alike; a viewer that reloads ``tileset.json`` meets new names for exactly the
changed nodes, and no cache can serve a stale one. The files of the tileset before are kept (a viewer that read it a
moment ago still finds them), older ones are deleted.

Bounding volumes are boxes in the world frame (z-up, metres; 3D Tiles turns glTF's y-up into z-up). The root's
``transform`` takes world to ECEF: for geodetic maps through the map's tangent plane (``world_from_map``), for any map
through ``--origin LAT,LON,HEIGHT[,HEADING]`` (the world origin, the site's lower-left corner, lands there; HEADING is
the bearing of the world's +y axis, degrees clockwise from north). Unitless maps without an origin have none.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from parkingtwin.errors import InputError
from parkingtwin.fusion import ColourMode
from parkingtwin.osm.units import ecef_from_enu

from .build import _tile_parts
from .compress import (
    Meshes,
    Textures,
    basisu_path,
    gltfpack_path,
    ktx2_textures,
    meshopt_files,
)
from .export import scene_glb
from .grid import TileId, tile_key
from .lod import GE_PER_TEXEL, LodNode, NodeInfo, tree_depth, update_tree
from .store import TileStore

__all__ = ["GE_PER_TEXEL", "Meshes", "Origin", "StoreNodes", "Textures", "TileCodecs", "TreeFiles", "TreePlace",
           "parse_origin", "root_transform", "tree_uri", "update_lod", "write_tileset", "write_tree"]



@dataclass(frozen=True)
class Origin:
    """Where the world origin lands: degrees, metres above the WGS84 ellipsoid, the world +y axis's bearing."""

    lat: float
    lon: float
    height_m: float = 0.0
    heading_deg: float = 0.0


def parse_origin(text: str) -> Origin:
    """``LAT,LON,HEIGHT[,HEADING]`` -> :class:`Origin`; anything else is an InputError naming ``--origin``."""
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) not in (3, 4) or not all(math.isfinite(x) for x in v) or abs(v[0]) > 90 or abs(v[1]) > 180:
        raise InputError("--origin", f"{text!r} is not LAT,LON,HEIGHT[,HEADING] (degrees, degrees, metres, degrees)",
                         "e.g. --origin 31.2304,121.4737,4.5,30")
    return Origin(*v)


def root_transform(store: TileStore, origin: Origin | None = None) -> np.ndarray | None:
    """(4, 4) world -> ECEF metres, or None for a map that is not on the Earth and no ``origin``."""
    if origin is not None:
        h = math.radians(origin.heading_deg)
        enu_from_world = np.eye(4)
        enu_from_world[:2, :2] = [[math.cos(h), math.sin(h)], [-math.sin(h), math.cos(h)]]
        return ecef_from_enu(origin.lon, origin.lat, origin.height_m) @ enu_from_world
    lonlat = store.attrs["map"].get("origin_lonlat")
    if lonlat is None:
        return None
    return ecef_from_enu(*lonlat) @ np.linalg.inv(np.asarray(store.attrs["world_from_map"], float))


def _current_bake(store: TileStore, tile: TileId, version: int) -> bytes | None:
    """The tile's baked GLB when it is of the committed ``version``, else None."""
    baked = store.read_baked(tile)
    return baked[1] if baked and baked[0] == version else None


def _leaf(store: TileStore, tile: TileId, mode: ColourMode) -> tuple[int, bytes, bool]:
    """A leaf's (version, GLB, built now): its current bake, else its cached or freshly made content."""
    version = int(store.state_info(tile).get("version", 0))
    baked = _current_bake(store, tile, version)
    if baked is not None:
        return version, baked, False
    key, sources = LodNode(0, *tile).key, {tile_key(tile): version}
    if store.lod_attrs(key).get("sources") == sources:
        return version, store.read_lod(key), False
    glb = scene_glb(_tile_parts(store, tile, None, mode), {"parkingtwin": {"tile": tile_key(tile), "version": version}})
    store.write_lod(key, glb, {"version": version, "sources": sources})
    return version, glb, True


class StoreNodes:
    """The store's ``lod/`` group as a :class:`~parkingtwin.tiles.lod.NodeCache`."""

    def __init__(self, store: TileStore) -> None:
        self.store = store

    def attrs(self, key: str) -> dict:
        return self.store.lod_attrs(key)

    def read(self, key: str) -> bytes:
        return self.store.read_lod(key)

    def write(self, key: str, glb: bytes, attrs: dict) -> None:
        self.store.write_lod(key, glb, attrs)


def update_lod(
    store: TileStore, mode: ColourMode = ColourMode.C, max_px: int = 2048, progress: bool = False
) -> tuple[dict[LodNode, list[LodNode]], dict[LodNode, NodeInfo], dict[LodNode, bytes]]:
    """Bring the store's level-of-detail tree up to date with its tiles (:func:`~parkingtwin.tiles.lod.update_tree`)."""
    return update_tree(store.tiles, tree_depth(store.grid.ni, store.grid.nj), lambda t: _leaf(store, t, mode),
                       StoreNodes(store), store.geometry.floor_texel_m, max_px, progress)


def content(store: TileStore, node: LodNode) -> bytes:
    """A node's GLB as the store keeps it (a leaf's current bake, else its ``lod/`` entry)."""
    if node.level == 0:
        tile = (node.i, node.j)
        baked = _current_bake(store, tile, int(store.state_info(tile).get("version", 0)))
        if baked is not None:
            return baked
    return store.read_lod(node.key)


def tree_uri(node: LodNode, version: int) -> str:
    """Where a node's GLB of ``version`` goes in a tileset directory: leaves under ``tiles/``, parents under
    ``lod/``, the version in the file's name."""
    return f"tiles/{node.i}_{node.j}_v{version}.glb" if node.level == 0 else f"lod/{node.key}_v{version}.glb"


def _box(b: tuple[float, float, float, float], z0: float, z1: float) -> list[float]:
    c = [(b[0] + b[2]) / 2, (b[1] + b[3]) / 2, (z0 + z1) / 2]
    return [*c, (b[2] - b[0]) / 2, 0, 0, 0, (b[3] - b[1]) / 2, 0, 0, 0, (z1 - z0) / 2]


def _json_tree(node: LodNode, tree: dict, info: dict, leaf_bounds: dict, z: tuple[float, float],
               uri: Callable[[LodNode, int], str]) -> tuple[dict, tuple]:
    """The tileset JSON of ``node`` and below, and the (x0, y0, x1, y1) its tiles cover."""
    if node.level == 0:
        b = leaf_bounds[(node.i, node.j)]
        kids = []
    else:
        kids, boxes = zip(*(_json_tree(k, tree, info, leaf_bounds, z, uri) for k in sorted(tree[node])), strict=False)
        b = (min(x[0] for x in boxes), min(x[1] for x in boxes), max(x[2] for x in boxes), max(x[3] for x in boxes))
    n = info[node]
    out = {"boundingVolume": {"box": _box(b, *z)},
           "geometricError": 0.0 if node.level == 0 else round(GE_PER_TEXEL * n.texel_m, 4),
           "content": {"uri": uri(node, n.version)},
           "extras": {"node": node.key, "level": node.level, "version": n.version}}
    if kids:
        out |= {"refine": "REPLACE", "children": list(kids)}
    return out, b


def _previous_tileset(path: Path) -> tuple[dict[str, int], set[str], dict]:
    """Node versions, content URIs and codecs of a tileset already written at ``path`` (none when there is none or
    it is unreadable)."""
    try:
        ts = json.loads(path.read_text())
        root, extras = ts["root"], ts["asset"].get("extras", {})
        codecs = {k: extras.get(k) for k in ("textures", "meshes")}
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return {}, set(), {}
    found, uris, todo = {}, set(), [root]
    while todo:
        t = todo.pop()
        if isinstance(t, dict):
            e, c = t.get("extras") or {}, t.get("content") or {}
            if isinstance(e, dict) and "node" in e:
                found[str(e["node"])] = e.get("version")
            if isinstance(c, dict) and isinstance(c.get("uri"), str):
                uris.add(c["uri"])
            todo += t.get("children") or []
    return found, uris, codecs


def _prune(out_dir: Path, keep: set[str]) -> int:
    """Delete the node files under ``tiles/`` and ``lod/`` that neither of the last two tilesets names."""
    gone = 0
    for sub in ("tiles", "lod"):
        for path in (out_dir / sub).glob("*_v*.glb"):
            if f"{sub}/{path.name}" not in keep:
                path.unlink(missing_ok=True)
                gone += 1
    return gone


def _encoders(textures: Textures, meshes: Meshes) -> tuple[Path | None, Path | None]:
    """The encoder each codec needs, or an InputError that says how to get it."""
    basisu = basisu_path() if textures == Textures.KTX2 else None
    gltfpack = gltfpack_path() if meshes == Meshes.MESHOPT else None
    if textures == Textures.KTX2 and basisu is None:
        raise InputError(
            "--textures ktx2", "the basisu encoder is not installed", "run ./install.sh, or pass --textures jpeg"
        )
    if meshes == Meshes.MESHOPT and gltfpack is None:
        raise InputError("--meshes meshopt", "gltfpack is not installed", "run ./install.sh, or pass --meshes plain")
    return basisu, gltfpack


def write_tileset(store: TileStore, out_dir: str | Path, origin: Origin | None = None, mode: ColourMode = ColourMode.C,
                  max_px: int = 2048, textures: Textures = Textures.KTX2, meshes: Meshes = Meshes.MESHOPT,
                  progress: bool = False) -> dict:
    """Update the store's levels of detail, then write ``out_dir/tileset.json`` and the node GLBs whose version
    changed since the tileset last written there (all of them when the codecs changed), encoded as ``textures`` and
    ``meshes`` say. Returns what was written: files, bytes per level, the bytes a viewer fetches to show the whole
    floor (the root) and to show it all at full detail (every leaf)."""
    t0 = time.perf_counter()
    encoders = _encoders(textures, meshes)
    tree, info, fresh = update_lod(store, mode, max_px, progress)
    g = store.geometry
    files = TreeFiles(tree, info, lambda n: fresh.get(n) or content(store, n))
    place = TreePlace({t: store.grid.bounds(t) for t in store.tiles}, (-g.slab_m, g.storey_height_m),
                      root_transform(store, origin))
    r = write_tree(Path(out_dir), files, place, TileCodecs(textures, meshes, encoders), progress=progress,
                   extras={"schema": store.attrs["schema"], "map": store.attrs["map"]["source"]})
    return {**r, "tiles": len(store.tiles), "seconds": round(time.perf_counter() - t0, 3)}


def _write_file(path: Path, data: bytes, basisu: Path | None) -> None:
    """One node's GLB at ``path`` (its textures to KTX2 first with ``basisu``), atomically."""
    if basisu is not None:
        data = ktx2_textures(data, basisu)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _write_files(nodes: list[LodNode], content_of: Callable[[LodNode], bytes], path_of: Callable[[LodNode], Path],
                 basisu: Path | None, progress: bool) -> None:
    """Every node's file: the contents made here, one after the other, their KTX2 encodes in a basisu process per
    core beside it (one basisu run encodes on one core: 331 ICPARK nodes took 82 s one at a time), at most two per
    core in flight (memory stays a few GLBs)."""
    workers = max(1, os.cpu_count() or 1) if basisu is not None else 1
    bar = tqdm(total=len(nodes), desc="tileset files", unit="file", disable=not progress, leave=False)
    with ThreadPoolExecutor(workers) as pool:
        flight: deque[Future] = deque()
        for node in nodes:
            flight.append(pool.submit(_write_file, path_of(node), content_of(node), basisu))
            while len(flight) > 2 * workers or (flight and flight[0].done()):
                flight.popleft().result()  # (an encoder's failure is raised here)
                bar.update()
        for f in flight:
            f.result()
            bar.update()
    bar.close()


@dataclass(frozen=True)
class TreeFiles:
    """A built level-of-detail tree: ``tree`` (node -> its children), ``info`` (node -> NodeInfo),
    ``content_of(node)``: the node's GLB; ``uri(node, version)``: where its file goes, a new name for each version."""

    tree: dict[LodNode, list[LodNode]]
    info: dict[LodNode, NodeInfo]
    content_of: Callable[[LodNode], bytes]
    uri: Callable[[LodNode, int], str] = tree_uri


@dataclass(frozen=True)
class TreePlace:
    """Where the tree stands: ``leaf_bounds`` tile -> (x0, y0, x1, y1) world metres; ``z``: the floor's (bottom,
    top) metres; ``transform``: (4, 4) world -> ECEF, or None (not on the Earth)."""

    leaf_bounds: dict
    z: tuple[float, float]
    transform: np.ndarray | None


@dataclass(frozen=True)
class TileCodecs:
    """How the node GLBs are encoded: ``textures``, ``meshes`` and the encoders' paths (basisu, gltfpack)."""

    textures: Textures = Textures.JPEG
    meshes: Meshes = Meshes.PLAIN
    encoders: tuple[Path | None, Path | None] = (None, None)


def write_tree(out_dir: Path, files: TreeFiles, place: TreePlace, codecs_used: TileCodecs = TileCodecs(),
               extras: dict | None = None, progress: bool = False) -> dict:
    """Write a built tree as ``out_dir/tileset.json`` and the GLBs whose node version changed since the tileset
    last written there (all of them when the codecs changed)."""
    tree, info, content_of, uri = files.tree, files.info, files.content_of, files.uri
    leaf_bounds, z, transform = place.leaf_bounds, place.z, place.transform
    basisu, gltfpack = codecs_used.encoders
    codecs = {"textures": codecs_used.textures.value, "meshes": codecs_used.meshes.value}
    before, old_uris, old_codecs = _previous_tileset(out_dir / "tileset.json")
    if old_codecs != codecs:
        before = {}

    def path_of(n: LodNode) -> Path:
        return out_dir / uri(n, info[n].version)

    todo = [n for n in tree if before.get(n.key) != info[n].version or not path_of(n).exists()]
    _write_files(todo, content_of, path_of, basisu, progress)
    if gltfpack is not None:
        meshopt_files([path_of(n) for n in todo], gltfpack)
    per_level: dict[int, int] = {}
    for node in tree:
        per_level[node.level] = per_level.get(node.level, 0) + path_of(node).stat().st_size
    root = max(tree, key=lambda n: n.level)
    body, _ = _json_tree(root, tree, info, leaf_bounds, z, uri)
    box = body["boundingVolume"]["box"]
    if transform is not None:
        body["transform"] = [float(x) for x in transform.T.reshape(-1)]  # column-major
    tileset = {"asset": {"version": "1.1", "generator": "parkingtwin", "extras": {**(extras or {}), **codecs}},
               # the error of drawing nothing: the whole site (a smaller figure would hide it from afar)
               "geometricError": round(max(2 * body["geometricError"], float(np.hypot(box[3], box[7]) * 2)), 3),
               "root": body}
    # (the glTF extensions the GLBs use are declared in each GLB: a tileset's extensionsUsed is for 3D Tiles ones)
    out_dir.mkdir(parents=True, exist_ok=True)
    tmp = out_dir / "tileset.json.tmp"
    tmp.write_text(json.dumps(tileset, indent=1))
    os.replace(tmp, out_dir / "tileset.json")  # a viewer reloading it sees the old tree or the new, never half
    _prune(out_dir, old_uris | {uri(n, info[n].version) for n in tree})
    return {"path": str(out_dir / "tileset.json"), "nodes": len(tree), "levels": root.level + 1,
            "files_written": len(todo), "nodes_built": sum(i.built for i in info.values()),
            "bytes_per_level": {str(k): v for k, v in sorted(per_level.items())}, **codecs,
            "root_bytes": per_level[root.level], "leaf_bytes": per_level[0], "placed": transform is not None}

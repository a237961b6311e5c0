"""Benchmark: the whole floor as a 3D Tiles tileset with levels of detail, built, rebuilt after one tile changes.

    .venv/bin/python benchmarks/bench_tileset.py [--store STORE] [--map ICPARK.osm] [--origin LAT,LON,H]

On a copy of STORE (default: ICPARK's static twin, built here; pass a reconstructed region's store to have fused
tiles): the first build (every leaf without a current bake drawn from the map, every parent merged), a second export
that finds nothing changed, and one after a synthetic observation of one tile (its leaf and ancestors only). Prints
bytes and texture sizes per level, the bytes a viewer fetches to show the whole floor (the root) against the flat
tileset (every leaf), and the share of the bytes that is geometry (what mesh compression could save at most).
"""

from __future__ import annotations

import argparse
import io
import json
import platform
import shutil
import tempfile
import warnings
from pathlib import Path

import numpy as np
import trimesh

from parkingtwin.params import Params
from parkingtwin.tiles.build import build_geometry
from parkingtwin.tiles.cache import TileCache
from parkingtwin.tiles.store import TileStore
from parkingtwin.tiles.synthetic import synthetic_update
from parkingtwin.tiles.tileset import Meshes, Textures, parse_origin, write_tileset

MAP = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ICPARK.osm"


def glb_shares(path: Path) -> tuple[int, int, tuple[int, int]]:
    """(image bytes, other bytes, largest image size) of one GLB."""
    import struct

    data = path.read_bytes()
    n = struct.unpack_from("<I", data, 12)[0]
    gltf = json.loads(data[20:20 + n])
    images = sum(gltf["bufferViews"][im["bufferView"]]["byteLength"] for im in gltf.get("images", []))
    scene = trimesh.load(io.BytesIO(data), file_type="glb", force="scene")
    sizes = [m.visual.material.baseColorTexture.size for m in scene.dump()
             if getattr(getattr(m.visual, "material", None), "baseColorTexture", None) is not None]
    return images, len(data) - images, max(sizes, default=(0, 0), key=lambda s: s[0] * s[1])


def levels(out: Path) -> list[dict]:
    ts = json.loads((out / "tileset.json").read_text())
    rows: dict[int, dict] = {}
    todo = [ts["root"]]
    while todo:
        node = todo.pop()
        todo += node.get("children", [])
        lv = node["extras"]["level"]
        img, rest, size = glb_shares(out / node["content"]["uri"])
        r = rows.setdefault(lv, {"level": lv, "nodes": 0, "bytes": 0, "image_bytes": 0, "largest_texture": (0, 0),
                                 "geometric_error_m": node["geometricError"]})
        r["nodes"] += 1
        r["bytes"] += img + rest
        r["image_bytes"] += img
        if size[0] * size[1] > r["largest_texture"][0] * r["largest_texture"][1]:
            r["largest_texture"] = size
    return [rows[k] for k in sorted(rows, reverse=True)]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--store", help="a store to copy (default: ICPARK's static twin)")
    ap.add_argument("--map", default=str(MAP))
    ap.add_argument("--textures", default="ktx2", choices=[t.value for t in Textures])
    ap.add_argument("--meshes", default="meshopt", choices=[m.value for m in Meshes])
    ap.add_argument("--origin", default="31.2304,121.4737,4.0,30", help="LAT,LON,HEIGHT[,HEADING] for unitless maps")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    try:
        if args.store:
            shutil.copytree(args.store, tmp / "twin.zarr")
        else:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                build_geometry(args.map, tmp / "twin.zarr", Params())
        store = TileStore.open(tmp / "twin.zarr", "r+")
        shutil.rmtree(tmp / "twin.zarr" / "lod", ignore_errors=True)  # a cold build
        fused = sum(1 for t in store.tiles if store.state_info(t))
        origin = parse_origin(args.origin) if store.attrs["map"].get("origin_lonlat") is None else None
        out = tmp / "ts"
        codecs = {"textures": Textures(args.textures), "meshes": Meshes(args.meshes)}
        first = write_tileset(store, out, origin, progress=True, **codecs)
        second = write_tileset(store, out, origin, **codecs)
        # the same tree written as baked (no KTX2, no meshopt): what the codecs save
        plain = write_tileset(store, tmp / "plain", origin, textures=Textures.JPEG, meshes=Meshes.PLAIN)
        t = store.tiles[len(store.tiles) // 2]
        x0, y0, x1, y1 = store.grid.bounds(t)
        update = synthetic_update(store, np.array([(x0 + x1) / 2, (y0 + y1) / 2]), np.random.default_rng(0),
                                  radius_m=2.0, per_tile=5000)
        with TileCache(store) as cache:
            for tile, obs in update.items():
                cache.fuse(tile, "bench", 1, obs)
        third = write_tileset(TileStore.open(tmp / "twin.zarr", "r+"), out, origin, **codecs)
        rows = levels(tmp / "plain")  # texture sizes and image shares, read from the uncompressed files
        for r in rows:
            r["bytes_compressed"] = first["bytes_per_level"][str(r["level"])]
        total = sum(r["bytes"] for r in rows)
        report = {
            "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}", "map": store.attrs["map"]["source"],
            "tiles": len(store.tiles), "tiles_fused": fused, "levels": first["levels"], "nodes": first["nodes"],
            "first_build_s": first["seconds"], "nothing_changed_s": second["seconds"],
            "one_tile_changed": {"tiles_touched": len(update), "nodes_built": third["nodes_built"],
                                 "files_written": third["files_written"], "seconds": third["seconds"]},
            "codecs": {k: v.value for k, v in codecs.items()},
            "root_bytes": first["root_bytes"], "flat_bytes": first["leaf_bytes"],
            "uncompressed": {"root_bytes": plain["root_bytes"], "flat_bytes": plain["leaf_bytes"],
                             "all_bytes": sum(plain["bytes_per_level"].values()), "seconds": plain["seconds"]},
            "all_bytes": sum(first["bytes_per_level"].values()),
            "root_vs_flat": round(first["root_bytes"] / first["leaf_bytes"], 4),
            "geometry_share_uncompressed": round(1 - sum(r["image_bytes"] for r in rows) / total, 4), "per_level": rows,
        }
        print(json.dumps(report, indent=1))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()

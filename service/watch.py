"""A watcher: keeps the newest GLB of every tile on disk, from a query at start (late joiners miss nothing) and the
live tile updates after it; with ``tileset``, also a 3D Tiles tileset over them (levels of detail rebuilt along the
changed tiles' paths, placed on the Earth as the worker's manifest says), so any 3D Tiles viewer follows the floor."""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from parkingtwin.tiles.compress import Meshes, Textures, basisu_path, gltfpack_path
from parkingtwin.tiles.grid import parse_tile_key
from parkingtwin.tiles.lod import DirNodes, LodNode, tree_depth, update_tree
from parkingtwin.tiles.tileset import TileCodecs, TreeFiles, TreePlace, write_tree

from .keys import EVERY_WORKER, Keys
from .messages import Rejected, decode_tile, patched_update, unpack, update_refusal
from .writers import live_workers

__all__ = ["Watcher", "tileset_codecs"]


def tileset_codecs() -> TileCodecs:
    """The codecs ``export`` writes where their encoders are installed (KTX2, meshopt), else JPEG and plain."""
    basisu, gltfpack = basisu_path(), gltfpack_path()
    return TileCodecs(Textures.KTX2 if basisu else Textures.JPEG, Meshes.MESHOPT if gltfpack else Meshes.PLAIN,
                      (basisu, gltfpack))


class Watcher:
    """Tile updates of one floor into ``out`` as ``<tile>.glb`` plus ``tiles.json`` (version, frames, bounds).

    The zenoh callback only keeps the last few payloads per tile, in arrival order (bounded); :meth:`poll` decodes
    them in that order and writes the newest it accepts (a late joiner's query may answer with a tile's map prior
    after a newer live update of it has arrived: the prior is then refused as stale, not written over the update).
    """

    KEEP = 4  # payloads kept per tile between two polls
    TILESET_EVERY_S = 2.0  # the tileset is rebuilt at most this often (a tile's path to the root: about a second)

    def __init__(self, session: zenoh.Session, keys: Keys, out: str | Path, tileset: bool = False) -> None:
        self.session, self.keys, self.out = session, keys, Path(out)
        self.tileset = tileset
        self.codecs = tileset_codecs() if tileset else TileCodecs()
        self.placement: dict | None = None  # the manifest's grid, z range and world -> ECEF, once one answers
        self._tileset_due = False
        self._tileset_at = 0.0
        self.out.mkdir(parents=True, exist_ok=True)
        self.newest: dict[str, list[bytes]] = {}
        self.cv = threading.Condition()
        self.tiles: dict[str, dict] = {}
        self.owners: dict[str, dict] = {}  # tiles removed by a tombstone: who removed them, at which version
        self.rejects = 0
        self.updates = 0
        self.sub = None
        self.alive = live_workers(session, keys)  # a tile whose writer is gone is taken from its new owner

    def _offer(self, key: str, payload: bytes) -> None:
        with self.cv:
            got = self.newest.setdefault(key, [])
            got.append(payload)
            del got[:-self.KEEP]
            self.cv.notify_all()

    def start(self, timeout_s: float = 10.0) -> Watcher:
        self.sub = self.session.declare_subscriber(self.keys.tile("*"), lambda s: self._offer(str(s.key_expr),
                                                                                            s.payload.to_bytes()))
        for reply in self.session.get(self.keys.tile("*"), timeout=timeout_s, **EVERY_WORKER):
            if reply.ok is not None:
                self._offer(str(reply.ok.key_expr), reply.ok.payload.to_bytes())
        if self.tileset:
            self.placement = self._ask_placement(timeout_s)
        return self

    def poll(self, timeout_s: float = 0.5) -> list[tuple[str, int]]:
        """Write what arrived; returns the (tile, version) pairs written (version 0: a tombstone removed the tile)."""
        with self.cv:
            if not self.newest:
                self.cv.wait(timeout_s)
            batch, self.newest = self.newest, {}
        done = []
        for key, payload in ((k, p) for k, ps in batch.items() for p in ps):
            got = self._take(key, payload)
            if got is None:
                continue
            if got[1] < 0:  # a texture update of a version not on disk: the whole tile, asked of its worker
                for reply in self.session.get(self.keys.tile(got[0]), timeout=5):
                    if reply.ok is not None and (whole := self._take(key, reply.ok.payload.to_bytes())):
                        done.append(whole)
                continue
            done.append(got)
        if done:
            tmp = self.out / ".tiles.json.tmp"
            tmp.write_text(json.dumps(self.tiles, indent=1, sort_keys=True))
            os.replace(tmp, self.out / "tiles.json")
            self._tileset_due = True
        if self.tileset and self._tileset_due and time.monotonic() - self._tileset_at >= self.TILESET_EVERY_S:
            self.write_tileset()
        return done

    def _take(self, key: str, payload: bytes) -> tuple[str, int] | None:
        """One tile update written (the tile and its version, 0 for a tombstone); None when refused or stale;
        version -1 when it patches textures of a version this watcher does not have."""
        try:
            u = decode_tile(payload, key)
        except Rejected:
            self.rejects += 1
            return None
        tile, version = u["tile"], u["version"]
        if tile != key.rsplit("/", 1)[-1] or not all(c.isdigit() or c in "_-" for c in tile):
            self.rejects += 1
            return None
        refused = update_refusal(self.tiles.get(tile) or self.owners.get(tile), u, self.alive)
        if refused is not None:
            self.rejects += refused != "stale"
            return None
        path = self.out / f"{tile}.glb"
        if u["removed"]:
            self.tiles.pop(tile, None)
            self.owners[tile] = {"worker": u.get("worker", ""), "version": version}  # the tombstone's writer
            path.unlink(missing_ok=True)
            self.updates += 1
            return tile, 0
        if "textures" in u:
            known = self.tiles.get(tile) if path.exists() else None  # (a GLB deleted under it: ask again)
            u = patched_update({"version": known["version"], "glb": path.read_bytes()} if known else None, u)
            if u is None:
                return tile, -1
        tmp = self.out / f".{tile}.glb.tmp"
        tmp.write_bytes(u["glb"])
        os.replace(tmp, path)
        self.tiles[tile] = {"version": version, "frames": u.get("frames", 0), "bounds": u.get("bounds"),
                            "worker": u.get("worker", "")}
        self.updates += 1
        return tile, version

    def _ask_placement(self, timeout_s: float = 2.0) -> dict | None:
        for reply in self.session.get(self.keys.manifest, timeout=timeout_s, **EVERY_WORKER):
            if reply.ok is None:
                continue
            try:
                m = unpack(reply.ok.payload.to_bytes(), "manifest")
            except Rejected:
                continue
            grid, z, texel = m.get("grid"), m.get("z_m"), m.get("floor_texel_m")
            if isinstance(grid, dict) and isinstance(z, list) and len(z) == 2 and isinstance(texel, float):
                T = m.get("ecef_from_world")
                return {"grid": grid, "z_m": (float(z[0]), float(z[1])), "floor_texel_m": texel,
                        "ecef_from_world": None if T is None else np.asarray(T, float).reshape(4, 4)}
        return None

    def write_tileset(self) -> dict | None:
        """``tileset.json`` over the tiles written so far (leaves: ``<tile>.glb``; parents: ``lod/``); None until a
        worker's manifest has said how the floor lies."""
        self.placement = self.placement or self._ask_placement()
        if self.placement is None or not self.tiles:
            return None
        self._tileset_due, self._tileset_at = False, time.monotonic()
        tiles = {parse_tile_key(k): e for k, e in self.tiles.items() if isinstance(e.get("bounds"), list)}
        grid = self.placement["grid"]
        cache = DirNodes(self.out / ".lod")
        tree, info, fresh = update_tree(
            sorted(tiles), tree_depth(int(grid["ni"]), int(grid["nj"])),
            lambda t: (int(tiles[t]["version"]), (self.out / f"{t[0]}_{t[1]}.glb").read_bytes(), False),
            cache, self.placement["floor_texel_m"])

        def content(n: LodNode) -> bytes:
            return fresh.get(n) or ((self.out / f"{n.i}_{n.j}.glb").read_bytes() if n.level == 0 else
                                    cache.read(n.key))

        place = TreePlace({t: tuple(e["bounds"]) for t, e in tiles.items()}, self.placement["z_m"],
                          self.placement["ecef_from_world"])
        return write_tree(self.out, TreeFiles(tree, info, content), place, self.codecs,
                          extras={"site": self.keys.site, "floor": self.keys.floor})

    def close(self) -> None:
        if self.sub is not None:
            self.sub.undeclare()
            self.sub = None
        self.alive.close()

"""Tile updates out: the floor's manifest (each tile's committed version, frames, baked version and bounds), the
updates put on each tile's key as the bake thread finishes them, and the answers to tile queries (a tile's newest
bake, or its map prior while no frame has reached it, so that a late joiner sees the whole floor)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import zenoh

from parkingtwin.tiles.build import prior_tile_glb
from parkingtwin.tiles.grid import TileId, parse_tile_key, tile_key
from parkingtwin.tiles.incremental import LiveBake
from parkingtwin.tiles.store import TileStore
from parkingtwin.tiles.tileset import root_transform

from .baker import Baker
from .keys import Keys
from .messages import MANIFEST_SCHEMA, TileHeader, encode_tile, pack

__all__ = ["TileUpdates", "placement"]


def placement(store: TileStore) -> dict:
    """What a watcher needs to lay the tiles out as a tileset: the floor's z range, its texel and world -> ECEF (None
    when the map is not on the Earth)."""
    g = store.geometry
    T = root_transform(store)
    return {"z_m": [-float(g.slab_m), float(g.storey_height_m)], "floor_texel_m": float(g.floor_texel_m),
            "ecef_from_world": None if T is None else T.tolist()}


class TileUpdates:
    """The manifest and the tile updates of worker ``name`` on ``session``. ``owns(key)``: whether this worker serves
    the tile (sharded: its ranges; ``sharded``: another worker answers for the rest). ``baker``: the bake thread whose
    newest bakes the queries read, set once it is made (it publishes through :meth:`published`)."""

    def __init__(self, session: zenoh.Session, store: TileStore, keys: Keys, name: str,
                 owns: Callable[[str], bool] = lambda key: True) -> None:
        self.session, self.store, self.keys, self.name, self.owns = session, store, keys, name, owns
        self.lock = threading.Lock()
        self.manifest = {tile_key(t): self.entry(t) for t in store.tiles}
        self.placement = placement(store)
        self.baker: Baker | None = None
        self.sharded = False
        self.withheld = 0  # bakes of tiles this worker was fenced off, not published
        self._priors: dict[str, bytes] = {}  # tile -> its map prior GLB (static)
        self._prior_lock = threading.Lock()

    def entry(self, tile: TileId) -> dict:
        """``tile``'s manifest entry as the store holds it."""
        info = self.store.state_info(tile)
        return {"version": int(info.get("version", 0)), "frames": int(info.get("frames", 0)),
                "baked": self.store.baked_version(tile), "bounds": list(self.store.grid.bounds(tile))}

    def refresh(self, tiles: list[TileId]) -> None:
        """Read ``tiles``' entries from the store again (after a takeover)."""
        entries = {tile_key(t): self.entry(t) for t in tiles}
        with self.lock:
            self.manifest.update(entries)

    def message(self) -> dict:
        """The manifest message: the grid, the map, the placement and the tiles this worker serves."""
        g = self.store.grid
        with self.lock:
            tiles = {k: dict(e) for k, e in self.manifest.items() if self.owns(k)}
        return {"schema": MANIFEST_SCHEMA, "site": self.keys.site, "floor": self.keys.floor, "worker": self.name,
                "grid": {"size_m": g.size_m, "ni": g.ni, "nj": g.nj},
                "world_from_map": self.store.attrs.get("world_from_map"), "tiles": tiles, "stamp_ns": time.time_ns(),
                **self.placement,
                "map": {k: self.store.attrs.get("map", {}).get(k) for k in ("sha256", "level", "source")}}

    def published(self, tile: TileId, version: int, bake: LiveBake, frames: int) -> None:
        """The bake thread's output: a tile update on the tile's key (texture-only where the bake says what
        changed since the version it patches), and the manifest entry. A tile this worker no longer owns (the store
        fenced it off the tile's range: its newer owner serves it) is withheld, and counted."""
        if not self.owns(tile_key(tile)):
            self.withheld += 1
            return
        self.put(tile, version, bake.glb, frames, bake.textures, bake.base)

    def tombstone(self, tile: TileId) -> None:
        """A reset tile's update: its committed version, no frames, no mesh."""
        self.put(tile, None, None)

    def put(self, tile: TileId, version: int | None, glb: bytes | None, frames: int = 0,
            textures: dict[str, bytes] | None = None, base: int = 0) -> None:
        """A tile update on the tile's key (a tombstone when ``glb`` is None; only the ``textures`` that changed since
        version ``base`` where given), then the tile's manifest entry (its ``frames``: those of the bake shown)."""
        entry = self.entry(tile)
        if glb is not None:
            entry.update(frames=frames, baked=version)
        k = tile_key(tile)
        header = TileHeader(self.keys.site, self.keys.floor, k, entry["version"] if glb is None else version,
                            frames if glb is not None else 0, entry["bounds"], worker=self.name)
        update = encode_tile(header, glb, textures=textures, base=base)
        self.session.put(self.keys.tile(k), update, congestion_control=zenoh.CongestionControl.BLOCK)
        with self.lock:
            self.manifest[k] = entry

    def on_tile_query(self, query: zenoh.Query) -> None:
        """Each asked tile's newest bake, or its map prior (version 0, no frames) while no frame has reached it; an
        error reply for a tile that does not exist."""
        asked = zenoh.KeyExpr(str(query.key_expr))
        with self.lock:
            known = {k: e["baked"] for k, e in self.manifest.items()}
        hits = [k for k in known if asked.intersects(zenoh.KeyExpr(self.keys.tile(k))) and self.owns(k)]
        theirs = self.sharded and str(asked).rsplit("/", 1)[-1] in known  # another worker's tile: it answers
        if not hits and "*" not in str(asked) and not theirs:
            query.reply_err(pack({"error": "not_found", "tile": str(asked).rsplit("/", 1)[-1],
                                  "detail": "no such tile on this floor"}))
            return
        for k in hits:
            got = self._read_baked(parse_tile_key(k)) if known[k] else None
            version, glb = got if got is not None else (0, self.prior(k))
            with self.lock:
                e = self.manifest[k]
            header = TileHeader(self.keys.site, self.keys.floor, k, version, e["frames"] if version else 0,
                                e["bounds"], worker=self.name)
            query.reply(self.keys.tile(k), encode_tile(header, glb))

    def on_manifest_query(self, query: zenoh.Query) -> None:
        query.reply(self.keys.manifest, pack(self.message()))

    def prior(self, key: str) -> bytes:
        """The tile's map prior GLB, made once (about 40 ms and 18 KB a tile on ICPARK)."""
        with self._prior_lock:
            got = self._priors.get(key)
        if got is None:  # made outside the lock: a query never waits for the warm-up's whole floor
            got = prior_tile_glb(self.store, parse_tile_key(key))
            with self._prior_lock:
                self._priors[key] = got
        return got

    def warm_priors(self, closing: threading.Event) -> None:
        """Make the priors of the tiles no frame has reached yet (ICPARK: about 10 s of one core), until ``closing``,
        so that a late joiner's query of the whole floor does not make them in zenoh's thread."""
        with self.lock:
            todo = sorted(k for k, e in self.manifest.items() if not e["baked"])
        for k in todo:
            if closing.is_set():
                return
            self.prior(k)

    def _read_baked(self, tile: TileId, retries: int = 3) -> tuple[int, bytes] | None:
        if self.baker is not None:
            with self.baker.stored.cv:
                got = self.baker.stored.latest.get(tile)
            if got is not None:
                return got
        for _ in range(retries):  # the fuse thread may replace the bake between reading its version and its bytes
            try:
                return self.store.read_baked(tile)
            except (KeyError, FileNotFoundError):
                time.sleep(0.01)
        return None

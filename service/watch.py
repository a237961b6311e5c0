"""A watcher: keeps the newest GLB of every tile on disk, from a query at start (late joiners miss nothing) and the
live tile updates after it."""

from __future__ import annotations

import json
import os
import threading
from pathlib import Path

import zenoh

from .keys import Keys
from .messages import Rejected, decode_tile, update_refusal

__all__ = ["Watcher"]


class Watcher:
    """Tile updates of one floor into ``out`` as ``<tile>.glb`` plus ``tiles.json`` (version, frames, bounds).

    The zenoh callback only keeps the last few payloads per tile, in arrival order (bounded); :meth:`poll` decodes
    them in that order and writes the newest it accepts (a late joiner's query may answer with a tile's map prior
    after a newer live update of it has arrived: the prior is then refused as stale, not written over the update).
    """

    KEEP = 4  # payloads kept per tile between two polls

    def __init__(self, session: zenoh.Session, keys: Keys, out: str | Path) -> None:
        self.session, self.keys, self.out = session, keys, Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.newest: dict[str, list[bytes]] = {}
        self.cv = threading.Condition()
        self.tiles: dict[str, dict] = {}
        self.owners: dict[str, dict] = {}  # tiles removed by a tombstone: who removed them, at which version
        self.rejects = 0
        self.updates = 0
        self.sub = None

    def _offer(self, key: str, payload: bytes) -> None:
        with self.cv:
            got = self.newest.setdefault(key, [])
            got.append(payload)
            del got[:-self.KEEP]
            self.cv.notify_all()

    def start(self, timeout_s: float = 10.0) -> Watcher:
        self.sub = self.session.declare_subscriber(self.keys.tile("*"), lambda s: self._offer(str(s.key_expr),
                                                                                            s.payload.to_bytes()))
        for reply in self.session.get(self.keys.tile("*"), timeout=timeout_s):
            if reply.ok is not None:
                self._offer(str(reply.ok.key_expr), reply.ok.payload.to_bytes())
        return self

    def poll(self, timeout_s: float = 0.5) -> list[tuple[str, int]]:
        """Write what arrived; returns the (tile, version) pairs written (version 0: a tombstone removed the tile)."""
        with self.cv:
            if not self.newest:
                self.cv.wait(timeout_s)
            batch, self.newest = self.newest, {}
        done = []
        for key, payload in ((k, p) for k, ps in batch.items() for p in ps):
            try:
                u = decode_tile(payload, key)
            except Rejected:
                self.rejects += 1
                continue
            tile, version = u["tile"], u["version"]
            if tile != key.rsplit("/", 1)[-1] or not all(c.isdigit() or c in "_-" for c in tile):
                self.rejects += 1
                continue
            refused = update_refusal(self.tiles.get(tile) or self.owners.get(tile), u)
            if refused == "stale":
                continue
            if refused is not None:
                self.rejects += 1
                continue
            if u["removed"]:
                self.tiles.pop(tile, None)
                self.owners[tile] = {"worker": u.get("worker", ""), "version": version}  # the tombstone's writer
                (self.out / f"{tile}.glb").unlink(missing_ok=True)
                done.append((tile, 0))
            else:
                tmp = self.out / f".{tile}.glb.tmp"
                tmp.write_bytes(u["glb"])
                os.replace(tmp, self.out / f"{tile}.glb")
                self.tiles[tile] = {"version": version, "frames": u.get("frames", 0), "bounds": u.get("bounds"),
                                    "worker": u.get("worker", "")}
                done.append((tile, version))
            self.updates += 1
        if done:
            tmp = self.out / ".tiles.json.tmp"
            tmp.write_text(json.dumps(self.tiles, indent=1, sort_keys=True))
            os.replace(tmp, self.out / "tiles.json")
        return done

    def close(self) -> None:
        if self.sub is not None:
            self.sub.undeclare()
            self.sub = None

"""How a store keeps two writers of one tile apart, and how it is reached: the :class:`CommitBackend` protocol and
its two implementations, chosen by where the store lives (``tiles/location.py``; the only place that asks).

- :class:`FlockBackend`, a local folder: a writer holds an exclusive ``flock`` per tile (``.locks/<key>.lock``,
  released by the kernel if the writer dies); a commit needs no claim.
- :class:`ClaimBackend`, object storage (and any other fsspec URL): there is no lock, so a commit first claims the
  tile's next version with an exclusive create of ``.commits/<key>/v<version>`` (S3 ``PUT`` with
  ``If-None-Match: *``); of two writers from one version exactly one gets it. A claim whose writer died mid-commit
  is dropped by the tile's next owner (:meth:`ClaimBackend.release_above`) or, failing that, after ``CLAIM_TTL_S``.

Either way :meth:`parkingtwin.tiles.store.TileStore.commit_state` then checks that the committed version is still
the one the writer's state descends from, so a stale writer raises :class:`CommitLost` and writes nothing.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

from parkingtwin.errors import InputError

from .grid import TileId, tile_key
from .location import ObjectPrefix, create_once, place, read_bytes, remove, store_exists

__all__ = ["CLAIM_TTL_S", "ClaimBackend", "CommitBackend", "CommitLost", "FlockBackend", "StaleBase", "TileLock",
           "TileLocked", "backend_for", "writer_record"]

CLAIM_TTL_S = 600.0  # a commit claim older than this, its version never committed, is a dead writer's
STALE_HINT = "one writer per tile: this writer's copy is stale; restart it (it resumes from the store)"


class TileLocked(InputError):
    """Another writer holds this tile."""


class CommitLost(TileLocked):
    """Another writer committed this tile first: this writer's state is stale and was not written."""


class StaleBase(CommitLost):
    """The tile's committed version is past the one this writer's state descends from (another writer's commit
    landed): writing it again cannot help; the tile must be loaded again (a sharded worker does, and fuses the frames
    it kept into it)."""


def writer_record(writer: str) -> bytes:
    """Who writes (JSON: the handle's id, host, pid, when): the body of a claim or an epoch file."""
    return json.dumps({"writer": writer, "host": socket.gethostname(), "pid": os.getpid(),
                       "at": time.time()}).encode()


class TileLock:
    """An exclusive, non-blocking writer lock on one tile at ``path`` (None: nothing to lock, the backend's claims
    keep writers apart); the kernel drops it when the holder dies."""

    def __init__(self, path: Path | None, tile: TileId) -> None:
        self.fd = -1
        if path is None:
            return
        path.parent.mkdir(parents=True, exist_ok=True)
        self.fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(self.fd)
            raise TileLocked(
                tile_key(tile), "another writer holds this tile", "one writer per tile: stop the other worker"
            ) from None
        os.ftruncate(self.fd, 0)
        os.write(self.fd, f"{os.getpid()}\n".encode())

    def release(self) -> None:
        if self.fd >= 0:
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = -1

    def __enter__(self) -> TileLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


class CommitBackend(Protocol):
    """What keeps the writers of a store's tiles apart (``path``: the store; ``writer``: this handle's id)."""

    path: str
    writer: str

    def lock(self, tile: TileId, check: Callable[[], None]) -> TileLock:
        """This writer's hold on ``tile`` while it fuses into it; :class:`TileLocked` if another writer holds it.
        ``check()`` raises when the store is gone, for a backend whose lock writes beside the store."""
        ...

    def claim(self, key: str, v: int) -> None:
        """Take version ``v`` of tile ``key`` for this writer's commit, or raise :class:`CommitLost`."""
        ...

    def committed(self, key: str, claim: int) -> None:
        """The commit that took ``claim`` is the committed one now: its claim goes."""
        ...

    def release_above(self, key: str, v: int) -> int:
        """Drop claims above committed version ``v`` (a writer that died mid-commit left them); how many."""
        ...

    def check_there(self, needed: bool) -> None:
        """Before zarr opens the store: with ``needed``, InputError when there is no store; an unreachable one is
        said plainly once (zarr would ask for several keys at once)."""
        ...

    def unreachable(self, exc: Exception) -> Exception:
        """The error to raise for ``exc`` from opening the store (``exc`` itself: not a matter of reaching it)."""
        ...


class FlockBackend:
    """A local folder's writers: a ``flock`` per tile; commits claim nothing."""

    def __init__(self, path: str, writer: str) -> None:
        self.path, self.writer = path, writer
        self.root = Path(path.removeprefix("file://"))

    def lock(self, tile: TileId, check: Callable[[], None]) -> TileLock:
        check()  # (a lock file would make the folder again)
        return TileLock(self.root / ".locks" / f"{tile_key(tile)}.lock", tile)

    def claim(self, key: str, v: int) -> None:
        return None

    def committed(self, key: str, claim: int) -> None:
        return None

    def release_above(self, key: str, v: int) -> int:
        return 0

    def check_there(self, needed: bool) -> None:
        return None  # zarr says it of a folder

    def unreachable(self, exc: Exception) -> Exception:
        return exc


class ClaimBackend:
    """Object storage's writers: an exclusive create per tile version (no lock)."""

    def __init__(self, path: str, writer: str) -> None:
        self.path, self.writer = path, writer

    def lock(self, tile: TileId, check: Callable[[], None]) -> TileLock:
        return TileLock(None, tile)  # nothing to hold: the claims keep writers apart, and nothing is written here

    def claim(self, key: str, v: int) -> None:
        claim, who = f".commits/{key}/v{v}", writer_record(self.writer)
        if create_once(self.path, claim, who):
            return
        held = self._record(claim)
        if held.get("writer") == self.writer:  # mine: a retried write
            return
        if time.time() - float(held.get("at", 0)) < CLAIM_TTL_S:
            raise CommitLost(key, f"another writer ({held.get('host')}, pid {held.get('pid')}) claimed version {v} "
                             "of this tile first", STALE_HINT)
        remove(self.path, claim)  # its writer died mid-commit long ago (a commit takes seconds)
        if not create_once(self.path, claim, who):
            raise CommitLost(key, f"another writer claimed version {v} of this tile first", STALE_HINT)

    def committed(self, key: str, claim: int) -> None:
        remove(self.path, f".commits/{key}/v{claim}")  # never a claim above the committed version: that is the fence

    def release_above(self, key: str, v: int) -> int:
        n = 0
        for extra in (1, 2):
            if self._record(f".commits/{key}/v{v + extra}"):
                remove(self.path, f".commits/{key}/v{v + extra}")
                n += 1
        return n

    def check_there(self, needed: bool) -> None:
        try:
            there = store_exists(self.path)
        except Exception as exc:
            raise self.unreachable(exc) from None
        if needed and not there:
            raise InputError(self.path, "no tile store there (no zarr.json)",
                             "build one with: parkingtwin geometry MAP --out STORE")

    def unreachable(self, exc: Exception) -> Exception:
        """An object store that cannot be opened: which URL, what the client said, what to check."""
        text = str(exc).splitlines()[0][:200] if str(exc) else exc.__class__.__name__
        return InputError(self.path, f"cannot open the object store ({exc.__class__.__name__}: {text})",
                          "check the bucket, AWS_ENDPOINT_URL and the credentials (AWS_ACCESS_KEY_ID, "
                          "AWS_SECRET_ACCESS_KEY)")

    def _record(self, claim: str) -> dict:
        try:
            return json.loads(read_bytes(self.path, claim))
        except (FileNotFoundError, ValueError):
            return {}


def backend_for(path: str, writer: str = "") -> CommitBackend:
    """The backend of a store at ``path``: claims at a URL, locks in a folder."""
    return ClaimBackend(path, writer) if isinstance(place(path), ObjectPrefix) else FlockBackend(path, writer)

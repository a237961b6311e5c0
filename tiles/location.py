"""Where a tile store lives: a local directory, or an object-storage URL (``s3://bucket/prefix``) through fsspec.

Object storage has no ``flock`` and no rename. What a commit needs from it is one exclusive create (S3 ``PUT`` with
``If-None-Match: *``, which s3fs sends for ``mode="create"``): :func:`create_once` is that, on every backend. An S3
endpoint other than AWS (MinIO, moto, Ceph) is named the way botocore reads it: ``AWS_ENDPOINT_URL`` (or
``AWS_ENDPOINT_URL_S3``), with ``AWS_ACCESS_KEY_ID``/``AWS_SECRET_ACCESS_KEY``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import fsspec

__all__ = ["is_url", "Folder", "ObjectPrefix", "place", "store_exists", "create_once", "read_bytes", "remove",
           "bytes_used", "local_name"]


def is_url(path: str) -> bool:
    """True for a store at a URL other than ``file://`` (no local directory to lock or measure)."""
    return "://" in path and not path.startswith("file://")


@dataclass(frozen=True)
class Folder:
    """A store in a local directory."""

    root: Path

    def exists(self) -> bool:
        return (self.root / "zarr.json").is_file()

    def create_once(self, key: str, data: bytes) -> bool:
        target = self.root / key
        target.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        return True

    def read_bytes(self, key: str) -> bytes:
        return (self.root / key).read_bytes()

    def remove(self, key: str) -> None:
        (self.root / key).unlink(missing_ok=True)

    def bytes_used(self) -> int | None:
        p = self.root
        return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else None

    def local_name(self, suffix: str) -> str:
        return str(self.root.with_suffix(suffix))


@dataclass(frozen=True)
class ObjectPrefix:
    """A store under an object-storage URL's prefix, through fsspec."""

    url: str

    def _fs(self) -> tuple[fsspec.AbstractFileSystem, str]:
        return fsspec.core.url_to_fs(self.url)

    def exists(self) -> bool:
        fs, root = self._fs()
        return fs.exists(f"{root}/zarr.json")

    def create_once(self, key: str, data: bytes) -> bool:
        fs, root = self._fs()
        try:
            fs.pipe_file(f"{root}/{key}", data, mode="create")
        except FileExistsError:
            return False
        return True

    def read_bytes(self, key: str) -> bytes:
        fs, root = self._fs()
        return fs.cat_file(f"{root}/{key}")

    def remove(self, key: str) -> None:
        fs, root = self._fs()
        try:
            fs.rm_file(f"{root}/{key}")
        except FileNotFoundError:
            pass

    def bytes_used(self) -> int | None:
        fs, root = self._fs()
        try:
            return int(fs.du(root, total=True))
        except FileNotFoundError:
            return None

    def local_name(self, suffix: str) -> str:
        return str(Path(self.url.rstrip("/").rsplit("/", 1)[-1]).with_suffix(suffix))


def place(path: str) -> Folder | ObjectPrefix:
    """Where the store at ``path`` lives (the one place that tells a folder from object storage)."""
    return ObjectPrefix(path) if is_url(path) else Folder(Path(path.removeprefix("file://")))


def store_exists(path: str) -> bool:
    """Whether a zarr group (``zarr.json``) is at ``path``."""
    return place(path).exists()


def create_once(path: str, key: str, data: bytes) -> bool:
    """Write ``data`` at ``path/key`` only if nothing is there (atomic: of two writers exactly one gets True)."""
    return place(path).create_once(key, data)


def read_bytes(path: str, key: str) -> bytes:
    """The bytes at ``path/key`` (FileNotFoundError when absent)."""
    return place(path).read_bytes(key)


def remove(path: str, key: str) -> None:
    """Delete ``path/key`` if it is there."""
    place(path).remove(key)


def bytes_used(path: str) -> int | None:
    """Bytes the store takes (a directory's files, or the objects under a URL's prefix); None when absent."""
    return place(path).bytes_used()


def local_name(path: str, suffix: str) -> str:
    """A local file named after the store, for what a command writes beside it (``lot.zarr`` -> ``lot.glb``; a
    URL's last component in the current directory)."""
    return place(path).local_name(suffix)

"""Where a tile store lives: a local directory, or an object-storage URL (``s3://bucket/prefix``) through fsspec.

Object storage has no ``flock`` and no rename. What a commit needs from it is one exclusive create (S3 ``PUT`` with
``If-None-Match: *``, which s3fs sends for ``mode="create"``): :func:`create_once` is that, on every backend. An S3
endpoint other than AWS (MinIO, moto, Ceph) is named the way botocore reads it: ``AWS_ENDPOINT_URL`` (or
``AWS_ENDPOINT_URL_S3``), with ``AWS_ACCESS_KEY_ID``/``AWS_SECRET_ACCESS_KEY``.
"""

from __future__ import annotations

import os
from pathlib import Path

import fsspec

__all__ = ["is_url", "store_exists", "create_once", "read_bytes", "remove", "bytes_used", "local_name"]


def is_url(path: str) -> bool:
    """True for a store at a URL other than ``file://`` (no local directory to lock or measure)."""
    return "://" in path and not path.startswith("file://")


def _fs(path: str) -> tuple[fsspec.AbstractFileSystem, str]:
    return fsspec.core.url_to_fs(path)


def store_exists(path: str) -> bool:
    """Whether a zarr group (``zarr.json``) is at ``path``."""
    if not is_url(path):
        return (Path(path.removeprefix("file://")) / "zarr.json").is_file()
    fs, root = _fs(path)
    return fs.exists(f"{root}/zarr.json")


def create_once(path: str, key: str, data: bytes) -> bool:
    """Write ``data`` at ``path/key`` only if nothing is there (atomic: of two writers exactly one gets True)."""
    if not is_url(path):
        target = Path(path.removeprefix("file://")) / key
        target.parent.mkdir(parents=True, exist_ok=True)
        try:
            fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        return True
    fs, root = _fs(path)
    try:
        fs.pipe_file(f"{root}/{key}", data, mode="create")
    except FileExistsError:
        return False
    return True


def read_bytes(path: str, key: str) -> bytes:
    """The bytes at ``path/key`` (FileNotFoundError when absent)."""
    if not is_url(path):
        return Path(path.removeprefix("file://"), key).read_bytes()
    fs, root = _fs(path)
    return fs.cat_file(f"{root}/{key}")


def remove(path: str, key: str) -> None:
    """Delete ``path/key`` if it is there."""
    if not is_url(path):
        Path(path.removeprefix("file://"), key).unlink(missing_ok=True)
        return
    fs, root = _fs(path)
    try:
        fs.rm_file(f"{root}/{key}")
    except FileNotFoundError:
        pass


def bytes_used(path: str) -> int | None:
    """Bytes the store takes (a directory's files, or the objects under a URL's prefix); None when absent."""
    if not is_url(path):
        p = Path(path.removeprefix("file://"))
        return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else None
    fs, root = _fs(path)
    try:
        return int(fs.du(root, total=True))
    except FileNotFoundError:
        return None


def local_name(path: str, suffix: str) -> str:
    """A local file named after the store, for what a command writes beside it (``lot.zarr`` -> ``lot.glb``; a
    URL's last component in the current directory)."""
    if not is_url(path):
        return str(Path(path.removeprefix("file://")).with_suffix(suffix))
    return str(Path(path.rstrip("/").rsplit("/", 1)[-1]).with_suffix(suffix))

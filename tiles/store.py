"""The tile store on zarr v3: the static twin (geometry) of one floor, and, per tile, the state later issues add.

Layout (``STORE`` is a directory, or any fsspec URL zarr accepts)::

    zarr.json                attrs: schema, map (source, sha256, profile, level, summary), world_from_map,
                             params, grid (size_m, ni, nj), tiles (keys), created
    geometry/tsdf            (nj*T, ni*T) float32 metres, T = S / voxel; chunk = one tile (extruded along z)
    geometry/floor_mask      (nj*N, ni*N) bool, N = S / floor_texel; chunk = one tile; row along +y
    geometry/ceiling_mask    (nj*Nc, ni*Nc) bool, Nc = S / ceiling_texel, as floor_mask (absent: no ceiling)
    geometry/vertices        (V, 3) float64 world metres  } all tiles concatenated; rows [v0, v1), [f0, f1), [w0, w1)
    geometry/faces           (F, 3) int32, tile-local     } of tile k are given by geometry/tile_index[k] =
    geometry/surface         (F,) uint8 Surface labels    }   (i, j, v0, v1, f0, f1, w0, w1)
    geometry/walls           (W, 4) float64 x0 y0 x1 y1, free space on the left
    geometry/tile_index      (K, 8) int64
    plan (group)             attrs: parking spaces (stable ids, names, polygons in world metres), lanes
    state/<key>              attrs: version (the committed one), frames, committed  <- the commit point
    baked/<key>/v<version>   (B,) uint8, the tile's GLB; attrs version, bytes
    lod/<level>_<i>_<j>      (B,) uint8, a level-of-detail node's GLB (``tiles.lod``); attrs version, sources (child
                             key -> version it was built from), texel_m
    state/<key>/v<version>/  floor (C, N, N) float32, wall (C, M) float32, ceiling (C, Nc, Nc) float32 (with a
                             ceiling), log (K, 3) int64 (robot, start, stop)
                             ranges of fused seq, attrs robots; C = len(fusion.CHANNELS)

    .commits/<key>/v<version>  object storage only: who claimed the tile's version (JSON; not zarr)
    .epochs/<name>/<epoch>     who took ownership ``name`` (a shard range) at that epoch (JSON, created once)

A checkpoint writes the new version beside the old one, then replaces the tile's ``state/<key>/zarr.json`` (a rename
on a local disk, a single ``PUT`` on object storage: atomic either way), then drops the version before the old one. A
reader reads the version first and then that version's arrays: it sees the old or the new state, never a mix. On a
local disk a writer holds an exclusive lock per tile (``flock`` on ``.locks/<key>.lock``, released by the kernel if
the writer dies). Object storage has no lock: there a checkpoint first claims the version with an exclusive create of
``.commits/<key>/v<version>`` (S3 ``PUT`` with ``If-None-Match: *``) and checks that the committed version is still
the one before; of two writers of one tile exactly one gets the version, the other raises :class:`CommitLost` and
writes nothing. A claim whose writer died mid-commit is dropped by the tile's next owner (:meth:`release_claims`) or,
failing that, after ``CLAIM_TTL_S``. Ownership is fenced as well as leased: each take of a shard range creates its
next epoch (:meth:`new_epoch`), and a commit made under an epoch that has a successor is refused (:class:`Fenced`),
checked before the arrays are written and again just before the commit point, so a worker cut off from the others
but not from the store stops writing once its range was taken over (what remains is the time of that one write).

The static geometry is written once; zarr writes no chunk that holds only the fill value, so empty tiles cost nothing.
"""

from __future__ import annotations

import hashlib
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np
import shapely
import shapely.geometry
import torch
import zarr
from zarr.codecs import BloscCodec

from parkingtwin.errors import InputError
from parkingtwin.fusion import C
from parkingtwin.geometry import StaticTwin, Surface, TileMesh
from parkingtwin.params import to_dict

from .commits import (
    STALE_HINT,
    CommitBackend,
    CommitLost,
    StaleBase,
    TileLock,
    TileLocked,
    backend_for,
    writer_record,
)
from .grid import TileGrid, TileId, tile_key
from .location import bytes_used, create_once, read_bytes
from .state import FrameLog, TileState
from .store_artefacts import Artefacts
from .store_layout import MESH_ARRAYS, StaticLayout

__all__ = ["SCHEMA", "AccessMode", "StoreGone", "TileStore", "TileLock", "TileLocked", "CommitLost", "Fenced",
           "StaleBase"]

AccessMode = Literal["r", "r+", "a", "w", "w-"]  # zarr's: read, read/write, create if absent, overwrite, create
# a tile state's arrays, by the surface they accumulate (state/<key>/v<version>/<name>)
STATE_ARRAYS = {Surface.FLOOR: "floor", Surface.WALL: "wall", Surface.CEILING: "ceiling"}
SCHEMA = "parkingtwin.store/3"  # 2: the accumulators gained the fallback tier (14 channels); 3: linear luminance (15)
_ROWS = 1 << 16  # chunk length of the concatenated mesh arrays and of wall accumulators
_STATE_CHUNK = 200  # floor accumulator chunks: 200 x 200 texels (4 m at 2 cm); unobserved chunks are not written
# the accumulators' codec: a demo tile's walls (6 MB) wrote in 30 ms against zstd's 71 ms, 2 % more bytes on its floor
_STATE_CODEC = BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")


def _write_sparse(group: zarr.Group, name: str, data: np.ndarray) -> None:
    """``data`` (C, n, n) as a chunked array of ``group`` whose never-observed (all-zero) chunks are not written.
    Found here, chunk by chunk, rather than by zarr's own check (a comparison with a full chunk of zeros each: 45 %
    of a commit's time on a demo tile)."""
    n = data.shape[1]
    arr = group.create_array(name, shape=data.shape, chunks=(data.shape[0], _STATE_CHUNK, _STATE_CHUNK),
                             dtype="float32", fill_value=0.0, compressors=_STATE_CODEC,
                             config={"write_empty_chunks": True})
    for a in range(0, n, _STATE_CHUNK):
        for b in range(0, data.shape[2], _STATE_CHUNK):
            block = data[:, a:a + _STATE_CHUNK, b:b + _STATE_CHUNK]
            if block.any():
                arr[:, a:a + _STATE_CHUNK, b:b + _STATE_CHUNK] = block


def _sha256(path: str) -> str | None:
    try:
        return hashlib.sha256(Path(path).read_bytes()).hexdigest()
    except OSError:
        return None


def _write_rasters(geo: zarr.Group, twin: StaticTwin, grid: TileGrid, tiles: list[TileId]) -> None:
    """The TSDF and the floor (and ceiling) sample masks, one chunk per tile; tiles not in ``tiles`` write nothing."""
    p = twin.params
    T = int(round(grid.size_m / p.voxel_m))
    N = int(round(grid.size_m / p.floor_texel_m))
    tsdf = geo.create_array("tsdf", shape=(grid.nj * T, grid.ni * T), chunks=(T, T), dtype="float32",
                            fill_value=float(p.tau_m))
    # the raster's corner is a voxel multiple at or below the origin: its pixel (r, c) is world voxel (r - r0, c - c0)
    r0, c0 = int(round(-twin.raster.y0 / p.voxel_m)), int(round(-twin.raster.x0 / p.voxel_m))
    mask = geo.create_array("floor_mask", shape=(grid.nj * N, grid.ni * N), chunks=(N, N), dtype="bool",
                            fill_value=False)
    Nc = int(round(grid.size_m / p.ceiling_texel_m)) if p.ceiling else 0
    ceiling = (geo.create_array("ceiling_mask", shape=(grid.nj * Nc, grid.ni * Nc), chunks=(Nc, Nc), dtype="bool",
                                fill_value=False) if Nc else None)
    for i, j in tiles:
        block = twin.tsdf[r0 + j * T: r0 + (j + 1) * T, c0 + i * T: c0 + (i + 1) * T]
        full = np.full((T, T), p.tau_m, np.float32)
        full[: block.shape[0], : block.shape[1]] = block
        tsdf[j * T:(j + 1) * T, i * T:(i + 1) * T] = full
        mask[j * N:(j + 1) * N, i * N:(i + 1) * N] = twin.samples[(i, j)].floor_mask
        if ceiling is not None:
            ceiling[j * Nc:(j + 1) * Nc, i * Nc:(i + 1) * Nc] = twin.samples[(i, j)].ceiling_mask


def _write_meshes(geo: zarr.Group, meshes: list[TileMesh], tiles: list[TileId]) -> None:
    """The tile meshes concatenated, with ``tile_index`` (K, 8): i, j and each tile's vertex, face and wall rows."""
    nv = np.cumsum([0] + [len(m.vertices) for m in meshes])
    nf = np.cumsum([0] + [len(m.faces) for m in meshes])
    nw = np.cumsum([0] + [len(m.walls) for m in meshes])
    index = np.array([[t[0], t[1], nv[k], nv[k + 1], nf[k], nf[k + 1], nw[k], nw[k + 1]]
                      for k, t in enumerate(tiles)], np.int64).reshape(-1, 8)

    def put(name: str, data: np.ndarray) -> None:
        geo.create_array(name, data=data, chunks=(_ROWS,) + data.shape[1:] if data.ndim else None)

    arrays = (np.concatenate([m.vertices for m in meshes]).astype(np.float64),
              np.concatenate([m.faces for m in meshes]).astype(np.int32),
              np.concatenate([m.surface for m in meshes]).astype(np.uint8),
              np.concatenate([m.walls.reshape(-1, 4) for m in meshes]).astype(np.float64))
    for name, data in zip(MESH_ARRAYS, arrays, strict=True):
        put(name, data)
    put("tile_index", index)


def _plan_attrs(plan) -> dict:
    """The plan's parking spaces (stable ids, names, polygons in world metres), lanes and markings, as attrs."""
    return {
        "spaces": [{"id": s.id, "name": s.name, "polygon": np.round(np.asarray(s.polygon.exterior.coords), 4).tolist(),
                    "tags": s.tags} for s in plan.spaces],
        "lanes": [np.round(np.asarray(lane.coords), 4).tolist() for lane in plan.lanes],
        "markings": [{"kind": m.kind, "name": m.name,
                      "geometry": shapely.geometry.mapping(shapely.set_precision(m.geometry, 1e-3))}
                     for m in plan.markings],
    }


class TileStore(StaticLayout, Artefacts):
    """A twin's store. Open with :meth:`open`, create with :meth:`create`. The versioned tile states, their commits
    and the epochs are here; the static twin's reads are :class:`StaticLayout` (``tiles/store_layout.py``), the
    occupancy, bakes and levels of detail :class:`Artefacts` (``tiles/store_artefacts.py``)."""

    def __init__(self, root: zarr.Group, path: str) -> None:
        self.root, self.path = root, path
        attrs = root.attrs.asdict()
        schema = attrs.get("schema")
        if schema != SCHEMA:
            older = isinstance(schema, str) and schema.startswith("parkingtwin.store/")
            raise InputError(path, f"{'a store of another ParkingTwin version' if older else 'not a ParkingTwin store'}"
                             f" (schema {schema!r}, this one reads {SCHEMA!r})",
                             "build one with: parkingtwin geometry MAP --out STORE")
        self.attrs: dict[str, Any] = attrs
        g = attrs["grid"]
        self.grid = TileGrid(g["size_m"], g["ni"], g["nj"])
        self._index = {(int(r[0]), int(r[1])): r for r in np.asarray(root["geometry/tile_index"][:])}
        self.writer = uuid.uuid4().hex  # names this handle's commit claims
        self.commits: CommitBackend = backend_for(path, self.writer)

    # -- creation ---------------------------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, twin: StaticTwin, params: Any, grid: TileGrid, overwrite: bool = True,
               extra: dict | None = None) -> "TileStore":
        """Write ``twin`` to a new store at ``path`` (a directory or an fsspec URL)."""
        path = str(path)
        try:
            root = zarr.open_group(path, mode="w" if overwrite else "w-")
        except Exception as exc:
            if (err := backend_for(path).unreachable(exc)) is exc:
                raise
            raise err from None
        geo = root.create_group("geometry")
        tiles = sorted(twin.meshes)
        _write_rasters(geo, twin, grid, tiles)
        _write_meshes(geo, [twin.meshes[t] for t in tiles], tiles)
        plan = twin.plan
        root.create_group("plan").attrs.update(_plan_attrs(plan))
        root.attrs.update({
            "schema": SCHEMA,
            "map": {**plan.summary(), "sha256": _sha256(plan.source), "origin_lonlat": plan.origin_lonlat},
            "world_from_map": plan.world_from_map.tolist(),
            "params": to_dict(params),
            "grid": {"size_m": grid.size_m, "ni": grid.ni, "nj": grid.nj},
            "tiles": [tile_key(t) for t in tiles],
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            **(extra or {}),
        })
        return cls(root, path)

    @classmethod
    def open(cls, path: str | Path, mode: AccessMode = "r") -> "TileStore":
        """The store at ``path`` (a folder or an object-storage URL), opened as zarr's ``mode`` says."""
        path = str(path)
        backend = backend_for(path)
        backend.check_there(mode in ("r", "r+"))
        try:
            root = zarr.open_group(path, mode=mode)
        except (FileNotFoundError, zarr.errors.GroupNotFoundError, ValueError) as exc:
            raise InputError(path, f"cannot open the tile store ({exc.__class__.__name__})",
                             "build one with: parkingtwin geometry MAP --out STORE") from None
        except Exception as exc:
            if (err := backend.unreachable(exc)) is exc:
                raise
            raise err from None
        return cls(root, path)

    def check_present(self) -> None:
        """Raise :class:`StoreGone` unless the store's root metadata still reads as this store (its schema and its
        creation time): a write into a store that is gone would make a broken one of its pieces (a folder and an
        object store alike create what they are asked to write)."""
        try:
            now = zarr.open_group(self.root.store, mode="r").attrs.asdict()
        except Exception:  # any failure to read it: not there, for a writer
            now = {}
        if now.get("schema") == SCHEMA and now.get("created") == self.attrs.get("created"):
            return
        raise StoreGone(self.path, "the tile store is gone: its root metadata " + (
            "names another store" if now.get("schema") == SCHEMA else "cannot be read (deleted, emptied, or its "
            "server restarted empty)"), "restore the store and restart the worker; nothing more was written to it")

    def state_info(self, tile: TileId) -> dict:
        """The committed version, frames fused and commit time of a tile ({} when never fused)."""
        try:
            return self.root[f"state/{tile_key(tile)}"].attrs.asdict()
        except KeyError:
            return {}

    def _read_committed(self, tile: TileId, read: Callable[[int], Any], empty: Callable[[], Any],
                        retries: int = 3) -> Any:
        """``read(version)`` of the tile's committed version (``empty()`` at version 0), read again when a writer
        committed twice between reading the version and its arrays (the version before last is dropped)."""
        for attempt in range(retries):
            version = int(self.state_info(tile).get("version", 0))
            if version == 0:
                return empty()
            try:
                return read(version)
            except (KeyError, FileNotFoundError):
                if attempt == retries - 1:
                    raise
                time.sleep(0.01)
        return empty()  # retries < 1: nothing read

    def load_state(self, tile: TileId, device: torch.device | str = "cpu", retries: int = 3) -> TileState:
        """The tile's committed fusion state (zeros at version 0 when it was never fused)."""
        self._check(tile)
        key = tile_key(tile)

        def read(version: int) -> TileState:
            g = self.root[f"state/{key}/v{version}"]
            name = STATE_ARRAYS
            floor = torch.from_numpy(g[name[Surface.FLOOR]][:].reshape(C, -1)).to(device)
            wall = torch.from_numpy(g[name[Surface.WALL]][:]).to(device)
            ceiling = (torch.from_numpy(g[name[Surface.CEILING]][:].reshape(C, -1)).to(device)
                       if name[Surface.CEILING] in g
                       else torch.zeros((C, self.ceiling_n ** 2), device=device))
            log = FrameLog.from_arrays(list(g.attrs["robots"]), g["log"][:])
            return TileState(tile, floor, wall, version, log, ceiling=ceiling, committed=version)

        return self._read_committed(tile, read, lambda: TileState.empty(
            tile, self.floor_n ** 2, self.wall_count(tile), device, self.ceiling_n ** 2), retries)

    def load_log(self, tile: TileId, retries: int = 3) -> FrameLog:
        """The frames the tile's committed state holds (only its log is read; empty when never fused)."""
        key = tile_key(tile)

        def read(version: int) -> FrameLog:
            g = self.root[f"state/{key}/v{version}"]
            return FrameLog.from_arrays(list(g.attrs["robots"]), g["log"][:])

        return self._read_committed(tile, read, FrameLog, retries)

    def load_band(self, tile: TileId, ys: slice, xs: slice, device: torch.device | str = "cpu",
                  part: Surface = Surface.FLOOR, retries: int = 3) -> torch.Tensor:
        """(C, h, w) float32 of the committed ``part`` (floor or ceiling) accumulators in rows ``ys`` and columns
        ``xs``, or (C, m) of the wall samples ``ys`` (``xs`` unused) (zeros when never fused, or a ceiling never
        written); only the chunks under the band are read (the bake's seam halo)."""
        name = STATE_ARRAYS[Surface(part)]
        if part == Surface.WALL:
            shape, index = (C, len(range(self.wall_count(tile))[ys])), (slice(None), ys)
        else:
            n = self.floor_n if part == Surface.FLOOR else self.ceiling_n
            shape, index = (C, len(range(n)[ys]), len(range(n)[xs])), (slice(None), ys, xs)
        zeros = lambda: torch.zeros(shape, device=device)  # noqa: E731

        def read(v: int) -> torch.Tensor:
            g = self.root[f"state/{tile_key(tile)}/v{v}"]
            return torch.from_numpy(g[name][index]).to(device) if name in g else zeros()

        return self._read_committed(tile, read, zeros, retries)

    def release_claims(self, tile: TileId) -> int:
        """Drop the claims above the tile's committed version (a writer that died mid-commit left them): for the
        tile's new owner, once the old one is known gone (its liveliness token vanished). Returns how many."""
        return self.commits.release_above(tile_key(tile), int(self.state_info(tile).get("version", 0)))

    def new_epoch(self, name: str) -> int:
        """The next epoch of the ownership ``name`` (a shard range, ``"<r>of<n>"``): 1, 2, ... in the order they are
        taken, each exactly once (an exclusive create of ``.epochs/<name>/<epoch>``, on a folder and on object
        storage alike). A writer holding an older epoch is fenced off: :meth:`commit_state` refuses its commits."""
        if not name or "/" in name or name.startswith("."):
            raise ValueError(f"{name!r} is not an ownership name")
        e = self._latest_epoch(name)
        who = writer_record(self.writer)
        while not create_once(self.path, f".epochs/{name}/{e + 1:012d}", who):
            e += 1
        return e + 1

    def _latest_epoch(self, name: str) -> int:
        """The newest epoch of ``name`` taken so far (0: none), by doubling then halving over the exclusive files."""
        taken = lambda e: self._has(f".epochs/{name}/{e:012d}")  # noqa: E731
        hi = 1
        while taken(hi):
            hi *= 2
        lo = hi // 2  # taken(lo) or lo == 0; not taken(hi); epochs are taken in order, without gaps
        while hi - lo > 1:
            mid = (lo + hi) // 2
            lo, hi = (mid, hi) if taken(mid) else (lo, mid)
        return lo

    def _has(self, key: str) -> bool:
        try:
            read_bytes(self.path, key)
            return True
        except FileNotFoundError:
            return False

    def check_fence(self, key: str, fence: tuple[str, int] | None) -> None:
        """Refuse a commit under ``fence`` (ownership name, epoch) once a newer epoch of that ownership exists."""
        if fence is not None and self._has(f".epochs/{fence[0]}/{fence[1] + 1:012d}"):
            raise Fenced(key, f"range {fence[0]} was taken over (epoch {fence[1] + 1}) since this writer took it at "
                         f"epoch {fence[1]}: the commit is refused", "this worker owns the range no more")

    def commit_state(self, state: TileState, fence: tuple[str, int] | None = None) -> int:
        """Write ``state`` under its label (:meth:`TileState.label`; above its ``committed`` version, which it
        replaces) and make it the committed one (atomic). Returns the version. ``fence``: (ownership, epoch) the
        writer holds (:meth:`new_epoch`), checked before the write and again just before the commit point.

        Raises :class:`StaleBase` (a :class:`CommitLost`) when another writer committed this tile since
        ``state.committed`` was read, :class:`CommitLost` when another writer claimed its next version first, and
        :class:`Fenced` when the ownership was taken over since its epoch."""
        key = tile_key(state.tile)
        v, base = state.commit_label(), state.committed
        self.check_present()
        self.check_fence(key, fence)
        self.commits.claim(key, base + 1)  # the claim is on the successor of ``base``: of two writers from it, one wins
        info = self.state_info(state.tile)
        now = int(info.get("version", 0))
        if now == v and info.get("previous") == base and info.get("writer") == self.writer:
            self._after_commit(key, info.get("replaced", {}), base)  # a retry: this very commit landed, its
            return self._committed(state, v)  # clean-up (below) failed (a disk gone read-only just then)
        if now != base:
            raise StaleBase(key, f"the tile is at version {now}, this writer's copy at {base}", STALE_HINT)
        g = self.root.require_group(f"state/{key}")
        self._write_version(g.create_group(f"v{v}", overwrite=True), state)  # leftovers of a dead writer go here
        before = dict(g.attrs)  # the commit that made ``base``: its predecessor and its claim go now
        self.check_fence(key, fence)  # again: the arrays took a while
        replaced = {"previous": before.get("previous", base - 1), "claim": before.get("claim", base)}
        g.attrs.update({"version": v, "frames": len(state.log), "committed": time.time(), "previous": base,
                        "claim": base + 1, "epoch": list(fence) if fence else None, "writer": self.writer,
                        "replaced": replaced})  # the commit point
        self._after_commit(key, replaced, base)
        return self._committed(state, v)

    def _write_version(self, vg: zarr.Group, state: TileState) -> None:
        """The arrays of ``state`` into its (new, empty) version group ``vg``."""
        _write_sparse(vg, STATE_ARRAYS[Surface.FLOOR], state.floor.reshape(C, self.floor_n, self.floor_n).cpu().numpy())
        nc = self.ceiling_n
        if nc:
            _write_sparse(vg, STATE_ARRAYS[Surface.CEILING], state.ceiling.reshape(C, nc, nc).cpu().numpy())
        vg.create_array(STATE_ARRAYS[Surface.WALL], data=state.wall.cpu().numpy(), chunks=(C, _ROWS),
                        compressors=_STATE_CODEC)
        robots, rows = state.log.to_arrays()
        vg.create_array("log", data=rows, chunks=(max(len(rows), 1), 3))
        vg.attrs["robots"] = robots

    def _after_commit(self, key: str, replaced: dict, base: int) -> None:
        """After a commit from ``base``: drop the version before ``base`` and the claim of the commit replaced
        (``replaced``: its ``previous`` and ``claim``). Readers of ``base`` may still be reading it: kept. Idempotent,
        so that a commit retried after a failure here finishes it."""
        old = int(replaced.get("previous", base - 1))
        g = self.root[f"state/{key}"]
        if old != base and f"v{old}" in g:
            del g[f"v{old}"]
        self.commits.committed(key, int(replaced.get("claim", base)))

    @staticmethod
    def _committed(state: TileState, v: int) -> int:
        state.version, state.committed, state.dirty, state.unsaved = v, v, False, False
        return v

    def lock(self, tile: TileId) -> "TileLock":
        """Take the tile's writer lock (non-blocking); raises :class:`TileLocked` if another writer holds it.

        Locks are ``flock`` files beside a local store. A store at a URL (``memory://``, ``s3://``...) gets no lock:
        there, each commit's claim (:meth:`commit_state`) is what keeps two writers of a tile apart.
        """
        return self.commits.lock(tile, self.check_present)

    def bytes_on_disk(self) -> int | None:
        """Bytes the store takes on its disk or object storage."""
        return bytes_used(self.path)

    def info(self) -> dict:
        g = self.root["geometry"]
        states = {tile_key(t): self.state_info(t) for t in self.tiles}
        fused = {k: v for k, v in states.items() if v}
        return {"store": self.path, "schema": SCHEMA, "map": self.attrs["map"], "grid": self.attrs["grid"],
                "tiles": len(self._index), "tiles_fused": len(fused),
                "frames_fused": sum(v.get("frames", 0) for v in fused.values()),
                "versions": {k: v["version"] for k, v in fused.items()},
                "vertices": int(g["vertices"].shape[0]), "faces": int(g["faces"].shape[0]),
                "bytes_on_disk": self.bytes_on_disk(), "created": self.attrs.get("created")}


class StoreGone(InputError):
    """The store a handle was opened on is no longer there: its root metadata cannot be read (deleted, emptied, a
    server restarted empty) or names another store."""


class Fenced(CommitLost):
    """The range this writer owned was taken over (a newer epoch exists): its commit was refused; it owns the range
    no more."""

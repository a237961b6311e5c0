"""Batch reconstruction on a Dask cluster: the frames of one or many sequences cut into partitions, each partition
fused on a Dask worker into tile sums of its own (starting from zero), the sums reduced by addition into the store.

Accumulators are sums, so the store equals the single-process run up to the float32 rounding of the order of
addition. Occupancy is a state machine over time and does not commute: the workers judge each frame (the costly part,
:meth:`OccupancyTracker.judge`) and the reduction applies the judgements in frame order. The workers read the static
twin from the store itself, so the store must be where they can reach it (a local path for a local cluster, an
``s3://`` URL for one across machines).
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from parkingtwin.datasets import open_dataset
from parkingtwin.errors import InputError
from parkingtwin.occupancy import OccupancyTracker
from parkingtwin.params import Params, to_dict

from .cache import TileCache
from .committer import Committer
from .grid import TileId, tile_key
from .partition_gain import PartitionAligner
from .prior_gain import measure_prior_gain, write_prior_gain
from .reconstruct import FuseRun, _fuse_all, _Tally, check_dataset_store, residues
from .shown_exposure import shown_ev, write_shown_exposure
from .state import FrameLog, TileState
from .store import TileLock, TileStore

__all__ = ["PartitionSums", "Partition", "partitions", "dask_client", "reconstruct_dask"]


class PartitionSums:
    """A store as one partition sees it: the static twin read from ``store``, tile states in memory from zero
    (a commit keeps a copy here, never writes the store)."""

    def __init__(self, store: TileStore) -> None:
        self.base = store
        self.states: dict[TileId, TileState] = {}

    def __getattr__(self, name: str):
        return getattr(self.base, name)  # geometry, samples, meshes, grid: the real store's

    def load_state(self, tile: TileId, device: torch.device | str = "cpu", retries: int = 3) -> TileState:
        got = self.states.get(tile)
        if got is not None:
            state = got.snapshot()
            return TileState(tile, state.floor.to(device), state.wall.to(device), state.version, state.log,
                             ceiling=state.ceiling.to(device), committed=state.version)
        b = self.base
        return TileState.empty(tile, b.floor_n ** 2, b.wall_count(tile), device, b.ceiling_n ** 2)

    def commit_state(self, state: TileState) -> int:
        keep = state.snapshot()
        keep.floor, keep.wall, keep.ceiling = keep.floor.cpu(), keep.wall.cpu(), keep.ceiling.cpu()
        self.states[state.tile] = keep
        v = state.commit_label()
        keep.version = keep.committed = v
        state.committed, state.unsaved = v, False
        return v

    def lock(self, tile: TileId) -> TileLock:
        return TileLock(None, tile)  # nothing is written to the store


@dataclass(frozen=True)
class Partition:
    """Frames ``start:stop`` of one sequence, logged under ``robot``."""

    dataset: str
    robot: str
    start: int
    stop: int


class _Judge:
    """Stands in for the run's occupancy tracker on a worker: keeps each frame's judgement for the reduction."""

    def __init__(self, tracker: OccupancyTracker) -> None:
        self.tracker, self.judged = tracker, []

    def observe(self, K, T_wc, depth, model_depth, mask, stamp_ns: int, ref: str = "") -> list:
        self.judged.append((stamp_ns, ref, self.tracker.judge(K, T_wc, depth, model_depth, mask)))
        return []


@dataclass
class PartitionResult:
    part: Partition
    states: dict = field(default_factory=dict)  # tile -> (floor, wall, ceiling numpy, log robots, log rows)
    judged: list = field(default_factory=list)  # (stamp_ns, ref, {space index: (view, taken)}) per frame
    tally: _Tally | None = None


def fuse_partition(part: Partition, store_path: str, params: Params, blind: bool, device: str, bag,
                   threads: int) -> PartitionResult:
    """A Dask task: the partition's frames fused from zero sums; returns the sums of the tiles they touched."""
    torch.set_num_threads(threads)
    store = TileStore.open(store_path)
    ds = open_dataset(part.dataset, camera_height_m=params.dataset.camera_height_m,
                      level=params.dataset.level_camera, photometric=params.dataset.photometric, bag=bag)
    sums = PartitionSums(store)
    judge = _Judge(OccupancyTracker(store.spaces(), params.occupancy))
    run = FuseRun(blind=blind, cache_mb=1e9, device=device, robot=part.robot, frames=range(part.start, part.stop))
    tally = _fuse_all(ds, part.dataset, sums, run, params, judge)
    out = PartitionResult(part, judged=judge.judged, tally=tally)
    for tile, s in sums.states.items():
        out.states[tile] = (*(_sparse(a) for a in (s.floor, s.wall, s.ceiling)), *s.log.to_arrays())
    return out


def _sparse(acc: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """(columns, values): the columns of a (C, M) accumulator any frame added to (int32 (K,), float32 (C, K)); what
    a partition sends back (a tile's floor is 26 MB dense, and most of it is never seen)."""
    a = acc.numpy()
    cols = np.flatnonzero(a.any(axis=0)).astype(np.int32)
    return cols, a[:, cols]


def partitions(datasets: list[tuple[str, str, int]], n: int) -> list[Partition]:
    """``n`` partitions of about equal frame counts over ``datasets`` [(path, robot, frames)], in frame order."""
    total = sum(f for _, _, f in datasets)
    size = max(1, -(-total // max(n, 1)))
    return [Partition(path, robot, a, min(a + size, frames)) for path, robot, frames in datasets
            for a in range(0, frames, size)]


def _reduce(cache: TileCache, states: dict) -> None:
    """Add one partition's sums ``states`` (:attr:`PartitionResult.states`) into the tiles (through the run's cache:
    each tile is committed once at the end, or when the cache evicts it); a frame a tile holds already is refused,
    not added twice."""
    for tile, (floor, wall, ceiling, robots, rows) in states.items():
        state = cache.get(tile)
        log = FrameLog.from_arrays(robots, rows)
        if state.log.overlaps(log):
            raise InputError(cache.store.path, f"tile {tile_key(tile)}: {state.log.overlaps(log)} frames are in two "
                             "partitions", "reconstruct each sequence once")
        for acc, (cols, values) in ((state.floor, floor), (state.wall, wall), (state.ceiling, ceiling)):
            acc[:, torch.from_numpy(cols).long()] += torch.from_numpy(values).to(acc.device)
        state.log = state.log.union(log)
        state.dirty = state.unsaved = True
        cache.dirty.add(tile)


def _check_not_fused(store: TileStore, parts: list[Partition]) -> None:
    """Refuse, before any partition is added, frames some tile of the store holds already (only the frame logs are
    read): a refused run leaves the store as it was."""
    for tile in store.tiles:
        log = store.load_log(tile)
        for p in parts:
            got = log.frames.get(p.robot, set())
            if any(p.start <= seq < p.stop for seq in got):
                raise InputError(p.dataset, f"frames of it (robot {p.robot}) are in tile {tile_key(tile)} of "
                                 f"{store.path} already: adding them would count them twice",
                                 "reconstruct into a new store, or each sequence once")


def _merged(tallies: list[_Tally]) -> _Tally:
    out = _Tally(sum(t.n for t in tallies))
    for t in tallies:
        for name in ("fuse_s", "decode_s", "wait_s", "occ_s", "register_s", "calibrate_s", "pixels", "weight",
                     "vehicle_weight"):
            setattr(out, name, getattr(out, name) + getattr(t, name))
        for name in ("tp", "fp", "fn"):
            setattr(out.stats, name, getattr(out.stats, name) + getattr(t.stats, name))
        out.skipped += t.skipped
        out.tiles |= t.tiles
        for mine, theirs in ((out.vehicle_floor, t.vehicle_floor), (out.vehicle_floor_fallback,
                                                                    t.vehicle_floor_fallback)):
            for key, got in theirs.items():
                mine.setdefault(key, []).extend(got)
    return out


def _occupancy(store: TileStore, params: Params, results: list[PartitionResult]) -> OccupancyTracker:
    tracker = OccupancyTracker(store.spaces(), params.occupancy, history=True)
    tracker.load(*store.read_occupancy())
    for r in sorted(results, key=lambda r: (r.part.dataset, r.part.start)):
        for stamp, ref, judged in r.judged:
            tracker.apply(judged, stamp, ref)
    store.write_occupancy(tracker.snapshot(), tracker.changes, tracker.history)
    return tracker


@contextmanager
def dask_client(workers: int | None, scheduler: str | None) -> Iterator[tuple]:
    """(client, torch threads per task): a local cluster of ``workers`` processes on 127.0.0.1 (no dashboard and no
    HTTP route: nothing listens beyond loopback, and nothing there answers HTTP), or the cluster at ``scheduler``."""
    from dask.distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout="10s")
        except OSError as exc:
            raise InputError(scheduler, f"no Dask scheduler answers ({exc})",
                             "start one (dask scheduler) and its workers, or use --workers N") from None
        with client:
            yield client, 1
        return
    import dask

    # no HTTP routes at all: with dashboard_address None alone, the scheduler still serves /health, /metrics and
    # more on 127.0.0.1:8787 (and the workers theirs)
    quiet = {"distributed.scheduler.http.routes": [], "distributed.worker.http.routes": []}
    with dask.config.set(quiet), LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None,
            scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}, worker_dashboard_address="127.0.0.1:0",
    ) as cluster, Client(cluster) as client:
        yield client, max(1, (os.cpu_count() or 1) // max(workers or 1, 1))


def _reduce_all(store: TileStore, futures: list, run: FuseRun, params: Params
                ) -> tuple[list[PartitionResult], PartitionAligner]:
    """The partitions' sums added into ``store`` as they finish (raw ones brought to one reference first), through a
    cache of ``run.cache_mb`` that commits each tile once; returns the results (their sums dropped) and the aligner
    (its gains and the frames' exposures at the twin's reference)."""
    from dask.distributed import as_completed
    from tqdm import tqdm

    results, bar = [], tqdm(total=len(futures), desc="partitions", unit="part", disable=not run.progress)
    committer = Committer(store, max_pending=4, give_up_s=10.0)
    with TileCache(store, run.cache_mb, run.device, committer=committer) as cache:
        aligner = PartitionAligner(cache, _reduce, params.exposure.min_twin_weight)
        for fut in as_completed(futures):
            r = fut.result()
            aligner.offer((r.part.dataset, r.part.start), r.states, [e["ev"] for e in r.tally.exposure.values()])
            r.states = {}  # the sums are in the tiles (or the aligner's); the judgements wait for the ordered pass
            results.append(r)
            bar.update()
        aligner.finish()
    committer.close()
    bar.close()
    return results, aligner


def reconstruct_dask(datasets: list[str | Path], store: TileStore, client, n_partitions: int,
                     params: Params = Params(), run: FuseRun | None = None, threads: int = 1) -> dict:
    """Fuse every frame of ``datasets`` into ``store`` on the Dask ``client``'s workers (``n_partitions`` tasks, each
    with ``threads`` torch threads), as ``run`` says (``blind``, ``device``, ``bag``, the reducing cache's
    ``cache_mb``, ``progress``); returns the figures of :func:`tiles.reconstruct.reconstruct` and the partitions'
    count and seconds (``run`` None: the defaults, a 2 GB cache)."""
    run = run or FuseRun(cache_mb=2048)
    blind, device, bag = run.blind, run.device, run.bag
    t0 = time.perf_counter()
    seqs = []
    for d in datasets:
        ds = open_dataset(d, camera_height_m=params.dataset.camera_height_m, level=params.dataset.level_camera,
                          photometric=params.dataset.photometric, bag=bag)
        check_dataset_store(d, ds, store)
        seqs.append((str(d), ds.sequence_id, len(ds)))
    if len({r for _, r, _ in seqs}) < len(seqs):
        raise InputError(", ".join(str(d) for d in datasets), "two sequences have the same identity (the same poses)",
                         "give each sequence once")
    parts = partitions(seqs, n_partitions)
    _check_not_fused(store, parts)
    futures = [client.submit(fuse_partition, p, store.path, params, blind, device, bag, threads, pure=False)
               for p in parts]
    results, aligner = _reduce_all(store, futures, run, params)
    tally = _merged([r.tally for r in results])
    tally.check_skipped(", ".join(str(d) for d in datasets))
    if aligner.evs:  # raw frames: the priors follow the seen colours, and the twin is shown at the median exposure
        write_prior_gain(store, measure_prior_gain(store, tally.tiles, params.fusion.colour_mode))
        write_shown_exposure(store, aligner.evs)
    occupancy = _occupancy(store, params, results)
    scene = Path(datasets[0]) / "gt" / "scene.json"
    residue = residues(store, tally, scene if len(datasets) == 1 else None)
    seconds = time.perf_counter() - t0
    result = {"frames": tally.n, "robots": [r for _, r, _ in seqs], "blind": blind, **residue,
              "occupancy": occupancy.counts_by_state(), **tally.figures(), "partitions": len(parts),
              "partition_gains": [{"dataset": k[0], "start": k[1], "gain": g, "shared": n}
                                  for k, g, n in aligner.gains],
              "shown_ev": shown_ev(store),
              "dask_workers": len(client.scheduler_info()["workers"]), "seconds": round(seconds, 2),
              "frames_per_s": round(tally.n / max(seconds, 1e-9), 2), "store_bytes": store.bytes_on_disk(),
              "params": {k: to_dict(params)[k] for k in ("dataset", "dynamic", "weights", "fusion", "occupancy")}}
    result["fuse_fps"] = result["frames_per_s"]  # the whole cluster's rate, not one worker's
    for key in ("peak_rss_mb_by_quarter", "peak_rss_mb_less_tile_states_by_quarter"):  # the driver's, not workers'
        del result[key]
    store.root.attrs["reconstruct"] = result
    store.attrs["reconstruct"] = result
    return result


"""The live service end to end on loopback: frames/s with 1, 2 and 4 robots, frame-to-tile-update latency at a
sustainable rate, and the worker's RSS over a long soak.

    .venv/bin/python benchmarks/bench_service.py DATASET [--robots 1 2 4] [--soak 10000]
    .venv/bin/python benchmarks/bench_service.py REGION --robots 4 --frames 4300 --rate 2.5 --queue 64 \
        --latency-rate 0 --keep out/region-live      # the region: four robots replay its four quarters at once

Each run: a fresh copy of the dataset's static store, a worker subprocess listening on 127.0.0.1, robot subprocesses
replaying disjoint parts of the dataset (as fast as they can for throughput; at a set rate for latency). The queue
is made large for the throughput runs so that nothing is dropped and frames/s is what the worker sustains; with
``--rate`` and ``--queue`` the robots send at a set rate into a bounded queue instead, and what the worker could not
take is counted as drops (fused + drops + rejects = sent is checked and printed).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import psutil
import zenoh

from parkingtwin.params import ServiceParams
from parkingtwin.service.messages import unpack
from parkingtwin.service.session import free_port, zenoh_config

PY = [sys.executable, "-m", "parkingtwin.cli"]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def _worker(store: Path, toml: Path, ep: str) -> subprocess.Popen:
    w = subprocess.Popen([*PY, "worker", "--store", str(store), "--listen", ep, "--idle-exit", "4", "--params",
                          str(toml), "--device", "cpu", "--json"], stdout=subprocess.PIPE, text=True, env=ENV)
    assert json.loads(w.stdout.readline())["event"] == "ready"
    return w


def _watch_memory(ep: str, parts: list) -> zenoh.Session:
    """Keep each status the worker publishes (every second) as (perf_counter s, its ``memory_mb``): where the
    worker's memory was, part by part. Returns the session (close it after the run)."""
    session = zenoh.open(zenoh_config("client", [ep]))

    def heard(sample: zenoh.Sample) -> None:
        memory = unpack(sample.payload.to_bytes(), "status").get("memory_mb")
        if memory:
            parts.append((time.perf_counter(), memory))

    session.declare_subscriber("parkingtwin/*/*/status/*", heard)
    return session


def _at_peak(parts: list) -> dict:
    """The worker's memory by part (MiB) in the status closest to its RSS peak."""
    return max(parts, key=lambda p: p[1].get("rss", 0))[1] if parts else {}


def _watch_rss(w: subprocess.Popen, peak: list[float], samples: list) -> None:
    """Sample the worker's RSS every 0.5 s until it exits (in a thread)."""
    p = psutil.Process(w.pid)
    while w.poll() is None:
        try:
            rss = p.memory_info().rss / 2**20
        except psutil.NoSuchProcess:
            return
        peak[0] = max(peak[0], rss)
        samples.append((time.perf_counter(), rss))
        time.sleep(0.5)


@dataclass(frozen=True)
class Case:
    """One run: ``robots`` robots sending ``frames`` between them at ``rate`` frames/s each (``loops`` times), the
    worker's inbox of ``queue`` frames a robot, its tile cache (``cache_mb``; None: the default) and ``infer``."""

    robots: int
    rate: str
    queue: int
    frames: int
    loops: int = 1
    cache_mb: float | None = None
    infer: bool = True


def run(dataset: Path, template: Path, work: Path, case: Case) -> dict:
    """One worker on loopback (its store a copy of ``template`` in ``work``) and the robots of ``case`` replaying
    ``dataset``; the worker's figures (its last status), peak RSS and RSS samples."""
    robots, rate, queue, frames = case.robots, case.rate, case.queue, case.frames
    loops, cache_mb, infer = case.loops, case.cache_mb, case.infer
    store = work / f"run{robots}_{rate}.zarr"
    shutil.rmtree(store, ignore_errors=True)
    shutil.copytree(template, store)
    toml = work / "p.toml"
    # a large queue (the throughput runs) is one without a bound in time too: nothing refused as late
    late = 0.0 if queue > 10_000 else ServiceParams().queue_s
    toml.write_text(f"[service]\nqueue = {queue}\nqueue_s = {late}\ninfer_unseen = {str(infer).lower()}\n"
                    + (f"cache_mb = {cache_mb}\n" if cache_mb else ""))
    ep = f"tcp/127.0.0.1:{free_port()}"
    w = _worker(store, toml, ep)
    peak, samples, parts = [0.0], [], []
    threading.Thread(target=_watch_rss, args=(w, peak, samples), daemon=True).start()
    watcher = _watch_memory(ep, parts)
    t0 = time.perf_counter()
    bounds = [round(k * frames / robots) for k in range(robots + 1)]
    procs = [subprocess.Popen([*PY, "robot", str(dataset), "--robot", f"r{k}", "--frames",
                               f"{bounds[k]}:{bounds[k + 1]}", "--rate", rate, "--loops", str(loops), "--connect", ep,
                               "--json"],
                              stdout=subprocess.PIPE, text=True, env=ENV) for k in range(robots)]
    sent = sum(json.loads(p.communicate()[0].strip().splitlines()[-1])["frames_sent"] for p in procs)
    out = w.communicate()[0]
    watcher.close()
    status = [json.loads(line) for line in out.splitlines() if line.startswith("{")][-1]
    busy = (status["last_fused"] or 0) - (status["first_received"] or 0)
    keys = ("drops", "rejects", "fuse_ms", "decode_ms", "bakes", "bake_s", "bake_held_s", "checkpoint_deferred_s",
            "latency_ms", "tiles_published", "inferred", "infer_s", "state", "load_average")
    return {"robots": robots, "rate": rate, "sent": sent, "fused": status["frames_fused"],
            "fps": round(status["frames_fused"] / busy, 2) if busy > 0 else None, **{k: status[k] for k in keys},
            "wall_s": round(time.perf_counter() - t0, 1), "peak_rss_mb": round(peak[0], 1), "rss": samples,
            "memory_at_peak_mb": _at_peak(parts)}


def _by_part(rss: list[tuple[float, float]], parts: int) -> list[float]:
    """Peak RSS (MB) in each of ``parts`` equal spans of the run's time."""
    if not rss:
        return []
    t0, t1 = rss[0][0], rss[-1][0]
    return [round(max([x for t, x in rss if t0 + k / parts * (t1 - t0) <= t <= t0 + (k + 1) / parts * (t1 - t0)]
                      or [0.0]), 1) for k in range(parts)]


def _stages(lat: dict) -> str:
    """The latency line: p50 / p95 / p99 end to end, and each stage's p50 / p95 and share of the total."""
    parts = ", ".join(f"{k} {v['p50']}/{v['p95']} ({100 * v['share']:.0f} %)" for k, v in lat.get("stages", {}).items())
    return f"latency p50 {lat['p50']} ms p95 {lat['p95']} ms p99 {lat.get('p99')} ms over {lat['n']} pairs [{parts}]"


def _throughput(ds: Path, template: Path, work: Path, n: int, args: argparse.Namespace) -> dict:
    r = run(ds, template, work, Case(n, args.rate, args.queue, args.frames, cache_mb=args.cache_mb,
                                     infer=not args.no_infer))
    r["rss_peak_by_quarter_mb"] = _by_part(r.pop("rss"), 4)
    drops, rejects = sum(r["drops"].values()), sum(r["rejects"].values())
    accounted = r["fused"] + drops + rejects
    print(f"{n} robot(s) at {args.rate} frames/s each, queue {args.queue}: {r['fused']}/{r['sent']} fused, "
          f"drops {drops} {r['drops']}, rejects {rejects} {r['rejects']} (fused + drops + rejects = {accounted}, "
          f"sent {r['sent']}), {r['fps']} frames/s end to end, fuse {r['fuse_ms']} ms + decode {r['decode_ms']} ms "
          f"per frame, {r['bakes']} bakes {r['bake_s']} s (held back {r['bake_held_s']} s, checkpoints put off "
          f"{r['checkpoint_deferred_s']} s), {r['inferred']} inferences left for later {r['infer_s']} s, "
          f"{_stages(r['latency_ms'])}, peak RSS {r['peak_rss_mb']} MB "
          f"(by quarter {r['rss_peak_by_quarter_mb']}; by part at the peak {r['memory_at_peak_mb']}); "
          f"worker {r['state']} at the end, load average "
          f"{r['load_average']}",
          flush=True)
    return r


def _latency(ds: Path, template: Path, work: Path, args: argparse.Namespace, one: dict | None) -> dict:
    rate = args.latency_rate or round(0.6 * 1000 / (one["fuse_ms"] + one["decode_ms"]), 1)
    r = run(ds, template, work, Case(1, str(rate), 64, args.frames))
    r.pop("rss")
    print(f"latency at {rate} frames/s (1 robot, default queue): {_stages(r['latency_ms'])}; drops {r['drops']}; "
          f"fuse {r['fuse_ms']} ms + decode {r['decode_ms']} ms per frame; load average {r['load_average']}",
          flush=True)
    return r


def _soak(ds: Path, template: Path, work: Path, args: argparse.Namespace) -> dict:
    n = len(list((ds / "pose").glob("*.txt")))
    loops = -(-args.soak // n)
    r = run(ds, template, work, Case(1, str(args.soak_rate), 64, n, loops=loops))
    # the robot sends at a constant rate: tenths of the run are tenths of the frames
    r["rss_peak_by_tenth_mb"] = _by_part(r.pop("rss"), 10)
    print(f"soak at {args.soak_rate} frames/s: {r['fused']}/{r['sent']} frames fused ({loops} loops of {n}), "
          f"drops {r['drops']}, {r['fps']} frames/s; peak RSS per tenth of the run (MB): "
          f"{r['rss_peak_by_tenth_mb']}", flush=True)
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset")
    ap.add_argument("--robots", type=int, nargs="*", default=[1, 2, 4])
    ap.add_argument("--frames", type=int, default=240, help="frames per throughput run (split over the robots)")
    ap.add_argument("--latency-rate", type=float, default=None, help="frames/s per robot for the latency run "
                                                                      "(default: 60 %% of the 1-robot throughput)")
    ap.add_argument("--soak", type=int, default=0, help="frames for the RSS soak (0: skip)")
    ap.add_argument("--soak-rate", type=float, default=10.0, help="frames/s of the soak's robot (below the worker's "
                                                                   "throughput, so the queue stays short)")
    ap.add_argument("--rate", default="max", help="frames/s per robot in the throughput runs (max)")
    ap.add_argument("--queue", type=int, default=100000, help="the worker's frame queue in the throughput runs "
                                                                "(large: nothing drops)")
    ap.add_argument("--cache-mb", type=float,
                    help="the worker's tile cache in the throughput runs ([service] cache_mb)")
    ap.add_argument("--no-infer", action="store_true", help="the live bake leaves unseen texels at the map's drawing "
                    "([service] infer_unseen = false)")
    ap.add_argument("--keep", help="keep the runs' stores in this folder (default: a temporary one, removed)")
    ap.add_argument("--json", help="write the figures here")
    args = ap.parse_args()
    from parkingtwin.params import Params
    from parkingtwin.tiles.build import build_geometry

    ds = Path(args.dataset)
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_service_"))
    work.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        template = Path(build_geometry(ds / "map.osm", work / "template.zarr", Params())[0].path)
    res = {"dataset": str(ds), "throughput": [_throughput(ds, template, work, n, args) for n in args.robots],
           "latency": None, "soak": None}
    if (res["throughput"] and args.latency_rate is None) or args.latency_rate:
        res["latency"] = _latency(ds, template, work, args, res["throughput"][0] if res["throughput"] else None)
    if args.soak:
        res["soak"] = _soak(ds, template, work, args)
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()

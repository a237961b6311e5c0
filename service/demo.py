"""The embedded default (``parkingtwin demo``): the whole service on loopback in one process tree.

A sim dataset; its static twin; zenoh in peer mode on 127.0.0.1; the worker and a watcher in this process; robots as
subprocesses replaying different parts of the route at the same time; then the whole-floor GLB and the figures.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path

import torch
import zenoh

from parkingtwin.errors import InputError
from parkingtwin.params import Params

from .keys import Keys
from .session import free_port, zenoh_config
from .watch import Watcher
from .worker import Worker, WorkerOptions, share_cores

__all__ = ["DemoOptions", "run_demo", "open_dashboard"]


def open_dashboard(endpoint: str, port: int = 8080, site: str = "demo", floor: str = "B1") -> dict:
    """A dashboard gateway in its own zenoh session (a client of the service like any other); returns its url and a
    ``close`` function. Falls back to a free port when ``port`` is taken."""
    from .dashboard import Gateway, serve

    session = zenoh.open(zenoh_config("peer", [endpoint]))
    gw = Gateway(session, Keys(site, floor)).start(timeout_s=2.0)
    try:
        httpd = serve(gw, "127.0.0.1", port)
    except OSError:
        httpd = serve(gw, "127.0.0.1", 0)

    def close() -> None:
        httpd.shutdown()
        gw.close()
        session.close()

    return {"url": f"http://127.0.0.1:{httpd.server_address[1]}/", "close": close, "gateway": gw}


def _dataset(out: Path, preset: str, width: int, height: int, frames: int | None, log) -> Path:
    from parkingtwin.sim import SimOptions, generate

    ds = out / "dataset"
    want = {"preset": preset, "width": width, "height": height}
    try:
        have = json.loads((ds / "summary.json").read_text())
        if all(have.get(k) == v for k, v in want.items()) and (frames is None or have.get("frames") == frames):
            log(f"dataset: {ds} (kept from an earlier run)")
            return ds
    except (OSError, ValueError):
        pass
    log(f"rendering the {preset} sim at {width} x {height} into {ds} ...")
    generate(preset, ds, frames=frames, options=SimOptions(width=width, height=height, progress=True))
    return ds


def _run_robots(ds: Path, n: int, robots: int, rate: float, ep: str, quiet: bool,
                procs: list[subprocess.Popen]) -> list[dict]:
    """Replay the dataset's frames split among ``robots`` robot processes (appended to ``procs`` as they start);
    their final JSON lines. A robot that fails raises with its error."""
    bounds = [round(k * n / robots) for k in range(robots + 1)]
    for k in range(robots):
        procs.append(subprocess.Popen(
            [sys.executable, "-m", "parkingtwin.cli", "robot", str(ds), "--robot", f"robot-{k + 1}", "--frames",
             f"{bounds[k]}:{bounds[k + 1]}", "--rate", f"{rate:g}", "--connect", ep, "--json"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"}))
    sent = []
    for k, p in enumerate(procs):
        stdout, stderr = p.communicate()
        if not quiet and stderr:
            sys.stderr.write(stderr)
        if p.returncode != 0:
            last = (stderr.strip().splitlines() or [f"exit code {p.returncode}"])[-1]
            raise RuntimeError(f"robot-{k + 1} failed (exit {p.returncode}): {last}")
        sent.append(json.loads(stdout.strip().splitlines()[-1]))
    return sent


@dataclass(frozen=True)
class DemoOptions:
    """What the demo runs: the sim ``preset`` at ``width`` x ``height``, ``frames`` (None: the preset's), replayed by
    ``robots`` robots at ``rate`` frames/s each; ``quiet``: no progress lines."""

    preset: str = "demo"
    width: int = 320
    height: int = 180
    frames: int | None = None
    robots: int = 2
    rate: float = 8.0
    quiet: bool = False


def _serve(store, keys: Keys, params: Params, out: Path, ds: Path, o: DemoOptions, log,
           on_ready) -> tuple[list[dict], dict, int]:
    """The worker and the watcher on loopback while the robots replay the ``o.frames`` of ``ds``; the robots'
    reports, the worker's last status and the tiles the watcher wrote."""
    n, robots, rate = o.frames, o.robots, o.rate
    ep = f"tcp/127.0.0.1:{free_port()}"
    stop = threading.Event()
    with zenoh.open(zenoh_config("peer", listen=[ep])) as session:
        worker = Worker(session, store, keys.site, keys.floor, WorkerOptions(params=params)).start()
        thread = threading.Thread(target=worker.run, args=(stop,), name="worker", daemon=True)
        thread.start()
        watcher = Watcher(session, keys, out / "tiles").start()
        watching = threading.Event()

        def watch() -> None:
            while not watching.is_set():
                watcher.poll(0.5)

        wthread = threading.Thread(target=watch, name="watcher", daemon=True)
        wthread.start()
        if on_ready is not None:
            on_ready(session, ep)
        log(f"worker serving {keys.base} on {ep}; {robots} robots replaying {n} frames at {rate:g} frames/s each")
        procs: list[subprocess.Popen] = []
        try:
            sent = _run_robots(ds, n, robots, rate, ep, o.quiet, procs)
            while not worker.inbox.empty() and thread.is_alive():  # frames received are fused before the stop
                time.sleep(0.1)
        finally:  # whatever failed, every part stops: the robots, the worker, the watcher
            for p in procs:
                if p.poll() is None:
                    p.kill()
            stop.set()
            thread.join(60)
            worker.close()
            time.sleep(0.5)
            watching.set()
            wthread.join(10)
            watcher.poll(0.1)
            watcher.close()
        return sent, worker.status_message(), len(watcher.tiles)


def run_demo(out: str | Path, options: DemoOptions = DemoOptions(), params: Params = Params(),
             on_ready=None) -> dict:
    """Run the demo as ``options`` say; returns its figures. ``on_ready(session, endpoint)`` runs once the worker
    serves (the dashboard hooks in there)."""
    o, robots, quiet = options, options.robots, options.quiet
    from parkingtwin.tiles.build import build_geometry, export_store
    from parkingtwin.tiles.evaluate import evaluate
    from parkingtwin.tiles.store import TileStore

    log = (lambda *_: None) if quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ds = _dataset(out, o.preset, o.width, o.height, o.frames, log)
    n = len(list((ds / "pose").glob("*.txt")))
    if robots > n // 2:
        raise InputError("--robots", f"{robots} robots for the dataset's {n} frames: at most {n // 2} (2 frames each)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        build_geometry(ds / "map.osm", out / "twin.zarr", params)
    threads = share_cores("cpu")
    sent, status, tiles_on_disk = _serve(TileStore.open(out / "twin.zarr", "r+"), Keys("demo", "B1"), params, out,
                                         ds, replace(o, frames=n), log, on_ready)
    torch.set_num_threads(threads)  # the worker is done: all cores to the evaluation
    log("assembling the whole floor and evaluating at the held-out views ...")
    store = TileStore.open(out / "twin.zarr")
    glb = export_store(store, out / "twin.glb")
    ev = evaluate(ds, store)
    return {"frames_sent": sum(s["frames_sent"] for s in sent), "frames_fused": status["frames_fused"],
            "drops": sum(status["drops"].values()), "rejects": sum(status["rejects"].values()),
            "tiles_published": status["tiles_published"], "tiles_on_disk": tiles_on_disk,
            "psnr": ev["psnr"], "ssim": ev["ssim"], "completeness": ev["completeness"],
            "occupancy": {k: ev.get(k) for k in ("occupancy_accuracy", "occupancy_observed", "occupancy_spaces")},
            "resends": status["resends"], "acks": {k: sum(s["acks"][k] for s in sent) for k in sent[0]["acks"]},
            "fuse_ms": status["fuse_ms"], "decode_ms": status["decode_ms"], "latency_ms": status["latency_ms"],
            "state": status["state"], "load_average": status["load_average"], "glb": glb["path"],
            "tiles_dir": str(out / "tiles"), "dataset": str(ds), "store": str(out / "twin.zarr"),
            "seconds": round(time.perf_counter() - t0, 1)}

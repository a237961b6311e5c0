"""Two workers sharing one floor on loopback, robots streaming, one worker SIGKILLed mid-run: the takeover.

    .venv/bin/python benchmarks/bench_shards.py DATASET [--robots 4] [--frames 200] [--rate 4] [--kill-after 8] [--s3]

A zenoh router, worker ``wa`` (--shard 0/2) and ``wb`` (--shard 1/2), each its own process, on a fresh static store
built from the dataset's map (a local directory, or with ``--s3`` a bucket on a moto S3 server started here); the
robots replay disjoint parts of the dataset at ``--rate``. ``wa`` is SIGKILLed ``--kill-after`` seconds after the
robots start. Prints when ``wb`` owned ``wa``'s range, what its status says about the takeover, and whether the store
equals the offline ``reconstruct`` of the same frames (frames per tile, and the largest relative difference of the
sums).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
import zenoh
from bench_dask import subset

from parkingtwin.service.keys import Keys
from parkingtwin.service.session import free_port, zenoh_config
from parkingtwin.tiles.store import TileStore

PY = [sys.executable, "-m", "parkingtwin.cli"]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def start(*args: str) -> subprocess.Popen:
    return subprocess.Popen([*PY, *args], stdout=subprocess.PIPE, text=True, env=ENV)


def ready(p: subprocess.Popen) -> dict:
    while True:
        line = p.stdout.readline()
        if not line:
            raise SystemExit(f"{p.args[3]} exited with {p.wait()}")
        if line.startswith("{"):
            return json.loads(line)


def last(p: subprocess.Popen) -> dict:
    out = p.communicate(timeout=600)[0]
    return json.loads([ln for ln in out.splitlines() if ln.startswith("{")][-1])


def s3_server() -> tuple[subprocess.Popen, str]:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    ENV.update(AWS_ENDPOINT_URL=url, AWS_ACCESS_KEY_ID="bench", AWS_SECRET_ACCESS_KEY="bench",
               AWS_DEFAULT_REGION="us-east-1")
    os.environ.update({k: ENV[k] for k in ("AWS_ENDPOINT_URL", "AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY",
                                           "AWS_DEFAULT_REGION")})
    for _ in range(200):
        try:
            urllib.request.urlopen(url, timeout=1).close()
            break
        except OSError:
            time.sleep(0.05)
    import s3fs

    s3fs.S3FileSystem(skip_instance_cache=True).mkdir("bench")
    return proc, "s3://bench/twin.zarr"


def compare(live: str, ref: str) -> tuple[bool, float]:
    a, b = TileStore.open(live), TileStore.open(ref)
    same, worst = True, 0.0
    for t in b.tiles:
        sa, sb = a.load_state(t), b.load_state(t)
        same &= sa.frames == sb.frames
        for x, y in ((sa.floor, sb.floor), (sa.wall, sb.wall), (sa.ceiling, sb.ceiling)):
            if y.numel():
                worst = max(worst, float((x - y).abs().max()) / max(float(y.abs().max()), 1e-12))
    return bool(same), worst


def stream(args: argparse.Namespace, live: str, tmp: Path) -> dict:
    """Router, two workers, the robots; SIGKILL ``wa``; returns wb's last status, when it owned wa's range, frames sent
    and the run's seconds."""
    (tmp / "p.toml").write_text("[service]\nstatus_every_s = 0.5\n")
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = start("router", "--listen", ep, "--json")
    ready(router)
    common = ["--store", live, "--connect", ep, "--mode", "peer", "--params", str(tmp / "p.toml"), "--device", "cpu",
              "--json"]
    wa = start("worker", *common, "--name", "wa", "--shard", "0/2")
    wb = start("worker", *common, "--name", "wb", "--shard", "1/2", "--idle-exit", "6")
    print("wa:", ready(wa)["shard"]["tiles"], "tiles; wb:", ready(wb)["shard"]["tiles"], "tiles")
    cuts = np.linspace(0, args.frames, args.robots + 1).astype(int)
    t0 = time.monotonic()
    robots = [start("robot", str(args.dataset), "--robot", f"r{k}", "--frames", f"{a}:{b}", "--rate", args.rate,
                    "--colour", "png", "--connect", ep, "--json")
              for k, (a, b) in enumerate(zip(cuts[:-1], cuts[1:], strict=True))]
    time.sleep(args.kill_after)
    wa.send_signal(signal.SIGKILL)
    wa.wait()
    killed, owned = time.monotonic(), None
    with zenoh.open(zenoh_config("client", [ep])) as session:
        while owned is None and time.monotonic() - killed < 60:
            for r in session.get(Keys("demo", "B1").status("wb"), timeout=2):
                if r.ok is not None and 0 in msgpack.unpackb(r.ok.payload.to_bytes())["shard"]["ranges"]:
                    owned = time.monotonic() - killed
            time.sleep(0.05)
    sent = sum(last(r)["frames_sent"] for r in robots)
    status = last(wb)
    router.terminate()
    return {"status": status, "owned_s": owned, "sent": sent, "wall_s": time.monotonic() - t0}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--rate", default="4")
    ap.add_argument("--kill-after", type=float, default=8.0)
    ap.add_argument("--s3", action="store_true")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    args.dataset = subset(args.dataset, args.frames, tmp / "ds")  # the offline run fuses the same frames
    moto, live = s3_server() if args.s3 else (None, str(tmp / "live.zarr"))
    for store in (live, str(tmp / "ref.zarr")):
        subprocess.run([*PY, "geometry", str(args.dataset / "map.osm"), "--out", store, "--json"], check=True,
                       capture_output=True, env=ENV, cwd=tmp)  # an s3 store's preview goes to the cwd
    run = stream(args, live, tmp)
    subprocess.run([*PY, "reconstruct", str(args.dataset), "--store", str(tmp / "ref.zarr"), "--json"], check=True,
                   capture_output=True, env=ENV)
    status = run["status"]
    sh = status["shard"]
    print(f"store: {'S3 (moto server)' if args.s3 else 'local directory'}; {args.robots} robots, {run['sent']} frames "
          f"sent at {args.rate}/s each, wa SIGKILLed {args.kill_after:.0f} s in; run {run['wall_s']:.1f} s")
    print(f"wb owned wa's range {run['owned_s']:.2f} s after the kill (polled by status queries); its takeovers: "
          f"{sh['takeovers']}")
    print(f"wb: frames fused {status['frames_fused']}, elsewhere {sh['frames_elsewhere']}, drops {status['drops']}, "
          f"rejects {status['rejects']}, kept {sh['replay_frames']} frames ({sh['replay_mb']} MB), "
          f"rss {status['rss_mb']} MB, latency p50/p95 {status['latency_ms']['p50']}/{status['latency_ms']['p95']} ms")
    same, worst = compare(live, str(tmp / "ref.zarr"))
    print(f"store equals the offline run: frames per tile {'equal' if same else 'DIFFER'}, largest relative "
          f"difference of the sums {worst:.1e}")
    if moto is not None:
        moto.terminate()


if __name__ == "__main__":
    main()

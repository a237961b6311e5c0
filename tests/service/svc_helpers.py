"""Helpers of the service tests: `parkingtwin` subprocesses, a worker in this process, store comparison."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import threading

import numpy as np

from parkingtwin.service.session import wait_ready  # noqa: F401  (the tests' ready line, as the benchmarks wait for it)

PY = [sys.executable, "-m", "parkingtwin.cli"]


STARTED: list[subprocess.Popen] = []  # killed after each test (tests/service/conftest.py): a failed test leaves none


def start(*args: str, env: dict | None = None, prefix: tuple[str, ...] = ()) -> subprocess.Popen:
    """A `parkingtwin` subprocess with JSON lines on stdout (``prefix``: a command that runs it, e.g. in a network
    namespace)."""
    proc = subprocess.Popen([*prefix, *PY, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})
    STARTED.append(proc)
    return proc


def kill_started(keep: int = 0) -> None:
    """Kill the subprocesses :func:`start` made, but the first ``keep``, that still run."""
    while len(STARTED) > keep:
        proc = STARTED.pop()
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def finish(proc: subprocess.Popen, timeout_s: float = 120) -> list[dict]:
    out, err = proc.communicate(timeout=timeout_s)
    assert proc.returncode == 0, err[-3000:]
    return [json.loads(line) for line in out.splitlines() if line.startswith("{")]


def frame_message(ds, i: int, robot: str = "r1", seq: int | None = None) -> bytes:
    """Frame ``i`` of an :class:`parkingtwin.datasets.IcparkDataset` as robot ``robot`` sends it (PNG colour)."""
    from parkingtwin.service.messages import FrameHeader, encode_frame

    f = ds.frame(i)
    return encode_frame(FrameHeader("demo", "B1", robot, i if seq is None else seq), f.T_wc, ds.K, f.rgb,
                        (f.depth * 1000).astype(np.uint16), colour_codec="png")


# The twins that must come out the same whoever fused the frames, in whatever order, fuse at the poses given: a
# camera's registration to the map carries a correction from frame to frame (parkingtwin/registration.py), so a robot
# that starts at frame 10, or a worker that restarts, registers the same frame from another history.
EXACT_POSES = "[registration]\nenabled = false\n"
# A test that checks every frame sent is fused once, on the first try, lets frames wait as long as they must: the
# worker's default bound in time ([service] queue_s) refuses, counted, what waits past it on a loaded machine.
EVERY_FRAME = "queue_s = 0.0\n"


def assert_same_twin(a, b, rtol: float = 1e-4) -> None:
    """Two stores hold the same fused accumulators in every tile (sums in another order: float tolerance)."""
    fused = 0
    for t in a.tiles:
        sa, sb = a.load_state(t), b.load_state(t)
        assert sa.frames == sb.frames, (t, sa.frames, sb.frames)
        for x, y in ((sa.floor, sb.floor), (sa.wall, sb.wall), (sa.ceiling, sb.ceiling)):
            x, y = x.numpy(), y.numpy()
            scale = max(float(np.abs(y).max()), 1e-6)
            assert np.abs(x - y).max() <= rtol * scale, (t, float(np.abs(x - y).max()), scale)
        fused += sa.frames > 0
    assert fused > 0


@contextlib.contextmanager
def worker_in_process(store_path, status_every_s: float, **service):
    """(worker, client session): a Worker on a copy of a store, serving on a loopback peer session in a thread of
    this process, and a second session connected to it (as a robot or a dashboard would be). ``service``: more
    ``[service]`` parameters (``queue_s`` 0 unless given: a robot replaying at full speed has every frame fused)."""
    import zenoh

    from parkingtwin.params import Params, ServiceParams
    from parkingtwin.service.session import free_port, zenoh_config
    from parkingtwin.service.worker import Worker, WorkerOptions
    from parkingtwin.tiles.store import TileStore

    ep = f"tcp/127.0.0.1:{free_port()}"
    params = Params(service=ServiceParams(**{"bake_every_s": 0.3, "commit_every_s": 0.3, "queue_s": 0.0,
                                             "status_every_s": status_every_s, **service}))
    stop = threading.Event()
    with zenoh.open(zenoh_config("peer", listen=[ep])) as ws, zenoh.open(zenoh_config("peer", [ep])) as cs:
        worker = Worker(ws, TileStore.open(store_path, "r+"), "demo", "B1", WorkerOptions(params=params)).start()
        thread = threading.Thread(target=worker.run, args=(stop,), daemon=True)
        thread.start()
        try:
            yield worker, cs, ep
        finally:
            stop.set()
            thread.join(30)
            worker.close()

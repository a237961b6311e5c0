"""Helpers of the service tests: free loopback ports, `parkingtwin` subprocesses, store comparison."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time

import numpy as np

PY = [sys.executable, "-m", "parkingtwin.cli"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(*args: str, env: dict | None = None) -> subprocess.Popen:
    """A `parkingtwin` subprocess with JSON lines on stdout."""
    return subprocess.Popen([*PY, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})


def wait_ready(proc: subprocess.Popen, timeout_s: float = 60) -> dict:
    """The worker's first JSON line ("ready")."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if line.startswith("{"):
            return json.loads(line)
        if proc.poll() is not None:
            raise AssertionError(f"process exited with {proc.returncode}: {proc.stderr.read()[-2000:]}")
    raise AssertionError("no ready line")


def finish(proc: subprocess.Popen, timeout_s: float = 120) -> list[dict]:
    out, err = proc.communicate(timeout=timeout_s)
    assert proc.returncode == 0, err[-3000:]
    return [json.loads(l) for l in out.splitlines() if l.startswith("{")]


def assert_same_twin(a, b, rtol: float = 1e-4) -> None:
    """Two stores hold the same fused accumulators in every tile (sums in another order: float tolerance)."""
    fused = 0
    for t in a.tiles:
        sa, sb = a.load_state(t), b.load_state(t)
        assert sa.frames == sb.frames, (t, sa.frames, sb.frames)
        for x, y in ((sa.floor, sb.floor), (sa.wall, sb.wall)):
            x, y = x.numpy(), y.numpy()
            scale = max(float(np.abs(y).max()), 1e-6)
            assert np.abs(x - y).max() <= rtol * scale, (t, float(np.abs(x - y).max()), scale)
        fused += sa.frames > 0
    assert fused > 0

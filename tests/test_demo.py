"""The README's main command: the embedded default runs the live service on loopback and writes what it says."""

import json
import subprocess
import sys

import pytest
import trimesh


@pytest.mark.slow
def test_demo_runs_the_live_service(tmp_path):
    r = subprocess.run([sys.executable, "-m", "parkingtwin.cli", "demo", "--preset", "tiny", "--out", str(tmp_path),
                        "--port", "0", "--json"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    for key in ("frames_sent", "frames_fused", "drops", "rejects", "tiles_published", "psnr", "ssim", "seconds"):
        assert key in out
    assert out["frames_sent"] == 40 and out["frames_fused"] == 40 and out["drops"] == 0 and out["rejects"] == 0
    assert out["tiles_published"] >= 1 and out["psnr"] > 15 and out["dashboard"].startswith("http://127.0.0.1:")
    scene = trimesh.load(tmp_path / "twin.glb", force="scene")
    assert len(scene.geometry) >= 4
    assert len(list((tmp_path / "tiles").glob("*.glb"))) == out["tiles_on_disk"] >= 1


@pytest.mark.parametrize(
    "flags, fragment",
    [
        (["--robots", "0"], "--robots: 0 robots"),
        (["--robots", "50"], "--robots: 50 robots for the dataset's 40 frames"),
        (["--rate", "nan"], "--rate: nan is not a number of frames per second from 0.1"),
        (["--frames", "1"], "--frames: 1 frames"),
    ],
)
def test_demo_flags_end_with_one_line(tmp_path, flags, fragment):
    r = subprocess.run([sys.executable, "-m", "parkingtwin.cli", "demo", "--preset", "tiny", "--out", str(tmp_path),
                        "--port", "0", "--json", *flags], capture_output=True, text=True, timeout=120)
    errors = [x for x in r.stderr.splitlines() if x.startswith("parkingtwin: error")]
    assert r.returncode == 2 and len(errors) == 1 and fragment in errors[0], r.stderr[-2000:]


def test_a_failing_part_stops_the_demo(tmp_path, monkeypatch):
    import threading
    import time

    from parkingtwin.service import demo

    def broken(*args, **kwargs):
        raise RuntimeError("robot-1 failed (exit 1): it was made to")

    monkeypatch.setattr(demo, "_run_robots", broken)
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match="robot-1 failed"):
        demo.run_demo(tmp_path, "tiny", quiet=True)
    assert time.monotonic() - t0 < 120
    assert not [t for t in threading.enumerate() if t.name in ("worker", "watcher")]  # every part stopped

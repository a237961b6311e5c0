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
    assert out["frames_sent"] == 40 and out["frames_fused"] == 40 and out["rejects"] == 0
    # every frame in the twin: one the worker refused for waiting too long on a loaded machine ([service] queue_s) is
    # counted, and its robot sent it again
    assert out["acks"]["unacked"] == 0 and out["drops"] <= out["acks"]["resent"], out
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
        demo.run_demo(tmp_path, demo.DemoOptions("tiny", quiet=True))
    assert time.monotonic() - t0 < 120
    assert not [t for t in threading.enumerate() if t.name in ("worker", "watcher")]  # every part stopped


def test_the_human_lines_carry_no_python_reprs():
    """The demo's text output printed ``{'occupancy_accuracy': ...}`` and bag-info ``{'no depth within tolerance':
    1}``: counts and records read as text."""
    import argparse

    from parkingtwin.cli import _demo_lines, counts_text

    assert counts_text({"queue_full": 2, "oversize": 1}) == "3 (queue_full 2, oversize 1)"
    assert counts_text({}) == counts_text(None) == counts_text(0) == "0"
    r = {"frames_sent": 40, "frames_fused": 40, "drops": 0, "rejects": {"bad_colour": 1}, "tiles_published": 5,
         "fuse_ms": 20.0, "latency_ms": {"p50": 100, "p95": 200}, "state": "normal", "load_average": [1.0, 1.0, 1.0],
         "psnr": 30.0, "ssim": 0.9, "completeness": 0.8, "seconds": 12.0, "glb": "g.glb", "tiles_dir": "t",
         "dataset": "d", "occupancy": {"occupancy_accuracy": 1.0, "occupancy_observed": 40, "occupancy_spaces": 48}}
    text = "\n".join(_demo_lines(argparse.Namespace(robots=2), r))
    assert "{" not in text and "'" not in text and "None" not in text
    assert "occupancy accuracy 1.000 (40 of 48 spaces observed)" in text and "1 (bad_colour 1) rejected" in text
    r["occupancy"] = {"occupancy_accuracy": None, "occupancy_observed": 0, "occupancy_spaces": 48}
    assert "no space observed" in "\n".join(_demo_lines(argparse.Namespace(robots=2), r))

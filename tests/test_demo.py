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

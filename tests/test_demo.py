"""The README's main command: the embedded default builds the ICPARK twin and writes what it says it writes."""

import json
import subprocess
import sys

import pytest
import trimesh


@pytest.mark.slow
def test_demo_writes_the_twin(tmp_path):
    r = subprocess.run([sys.executable, "-m", "parkingtwin.cli", "demo", "--out", str(tmp_path), "--json"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in r.stdout.strip().splitlines()]
    assert lines[0]["parking_spaces"] == 1397 and lines[0]["tiles"] == 237
    scene = trimesh.load(tmp_path / "twin.glb", force="scene")
    assert len(scene.geometry) >= 237
    assert (tmp_path / "tileset" / "tileset.json").exists() and (tmp_path / "twin.zarr" / "preview.png").exists()
    assert len(json.loads((tmp_path / "plan.geojson").read_text())["features"]) > 1397

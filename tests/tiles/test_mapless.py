"""``reconstruct --no-map``: a twin from the frames' depth alone, coloured by the method, as a GLB."""

import json

import numpy as np
import pytest
import trimesh

from parkingtwin.cli import main


def test_a_twin_without_a_map(tiny, tmp_path, capsys):
    out = tmp_path / "twin.glb"
    assert main(["reconstruct", str(tiny), "--no-map", "--out", str(out), "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["frames"] == 16 and got["glb"] == str(out) and got["params"]["fusion"]["max_width_px"] == 640
    mesh = trimesh.load(out, force="mesh")
    assert len(mesh.faces) == got["faces"] > 10_000
    assert got["vertices_coloured"] > 0.15 * got["vertices"]
    # glTF is y-up: the floor (z = 0 in the world) is the mesh's lowest dense layer, at y ~ 0
    assert abs(np.percentile(mesh.vertices[:, 1], 5)) < 0.1
    colours = np.asarray(mesh.visual.vertex_colors)[:, :3]
    assert colours.std() > 5  # markings, walls and floor: not one flat colour


@pytest.mark.parametrize("extra, said", [(["--store", "x.zarr"], "--store"), (["--workers", "2"], "--workers")])
def test_no_map_refuses_what_does_not_apply(tiny, capsys, extra, said):
    assert main(["reconstruct", str(tiny), "--no-map", *extra]) == 2
    err = capsys.readouterr().err
    assert said in err and err.count("\n") == 1


def test_a_store_or_no_map_is_required(tiny, capsys):
    assert main(["reconstruct", str(tiny)]) == 2
    err = capsys.readouterr().err
    assert "--store" in err and "--no-map" in err

"""Broken datasets and the wrong store: one line naming the file and the fault, exit 2, nothing silently defaulted;
frames without a usable pixel skipped and counted."""

import json
import os
import shutil

import cv2
import numpy as np
import pytest

from parkingtwin.cli import main
from parkingtwin.params import MapParams
from parkingtwin.sim import SimOptions, generate
from tests.conftest import LONDON


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    out = tmp_path_factory.mktemp("faults") / "ds"
    generate("tiny", out, seed=5, frames=10)
    return out


def _copy(seq, tmp_path, name="ds"):
    dst = tmp_path / name
    shutil.copytree(seq, dst)
    return dst


def _one_line(capsys, *fragments):
    err = capsys.readouterr().err.strip().splitlines()
    errors = [e for e in err if not e.startswith("warning:")]
    assert len(errors) == 1 and errors[0].startswith("parkingtwin: error: "), err
    for f in fragments:
        assert f in errors[0], errors[0]


def _reconstruct(ds, store) -> int:
    return main(["reconstruct", str(ds), "--store", str(store), "--device", "cpu", "--json"])


def _k(ds, **change):
    k = dict(np.load(ds / "K_rectified.npz"))
    K = k["K"].copy()
    for name, v in change.items():
        K[{"fx": (0, 0), "fy": (1, 1)}[name]] = v
    k["K"] = K
    np.savez(ds / "K_rectified.npz", **k)


@pytest.mark.parametrize("fault, fragments", [
    (lambda d: (d / "K_rectified.npz").write_bytes(b"PK\x03\x04 not a zip"), ["K_rectified.npz", "BadZipFile"]),
    (lambda d: _k(d, fx=1e-6, fy=1e-6), ["K_rectified.npz", "not a pinhole camera", "field of view"]),
    (lambda d: _k(d, fx=1e9), ["K_rectified.npz", "field of view"]),
    (lambda d: os.remove(d / "first_pose_osm.txt"), ["first_pose_osm.txt", "missing"]),
    (lambda d: os.remove(d / "pose" / "0005.txt"), ["pose/0005.txt", "missing"]),
    (lambda d: os.remove(d / "depth" / "0003.png"), ["depth/0003.png", "missing"]),
    (lambda d: (d / "color" / "0004.png").write_bytes((d / "color" / "0004.png").read_bytes()[:-30]),
     ["color/0004.png", "truncated"]),
])
def test_a_broken_dataset_is_one_line_and_exit_2(seq, tmp_path, capsys, fault, fragments):
    ds = _copy(seq, tmp_path)
    fault(ds)
    assert _reconstruct(ds, tmp_path / "s.zarr") == 2
    _one_line(capsys, *fragments)


def test_frames_without_a_usable_pixel_are_skipped_and_counted(seq, tmp_path, capsys):
    ds = _copy(seq, tmp_path)
    p = ds / "depth" / "0003.png"
    cv2.imwrite(str(p), np.zeros_like(cv2.imread(str(p), cv2.IMREAD_UNCHANGED)))
    assert _reconstruct(ds, tmp_path / "s.zarr") == 0
    out, err = capsys.readouterr()
    assert json.loads(out.strip().splitlines()[-1])["frames_skipped"] == 1
    assert "1 of 10 frames gave no usable pixel and were skipped (0003)" in err
    for q in (ds / "depth").glob("*.png"):
        cv2.imwrite(str(q), np.zeros_like(cv2.imread(str(q), cv2.IMREAD_UNCHANGED)))
    assert _reconstruct(ds, tmp_path / "t.zarr") == 2
    _one_line(capsys, "none of its 10 frames has a usable pixel")


def test_a_store_of_another_map_is_refused(seq, tmp_path, capsys):
    other = tmp_path / "other"
    generate("tiny", other, seed=6, frames=6, options=SimOptions(osm=str(LONDON)))
    assert _reconstruct(other, tmp_path / "london.zarr") == 0
    capsys.readouterr()
    assert _reconstruct(seq, tmp_path / "london.zarr") == 2
    _one_line(capsys, "london.zarr", "was built from another map")
    bare = _copy(seq, tmp_path, "bare")
    (bare / "map.json").unlink()
    (bare / "map.osm").unlink()  # no map record at all: where the cameras are still tells (when they are elsewhere)
    first = np.loadtxt(bare / "first_pose_osm.txt")
    first[0, 3] += 500.0
    np.savetxt(bare / "first_pose_osm.txt", first)
    assert _reconstruct(bare, tmp_path / "london.zarr") == 2
    _one_line(capsys, "over this store's free floor")


def test_the_level_a_sequence_was_recorded_on_is_kept(tmp_path, capsys):
    ds = tmp_path / "l1"
    generate("tiny", ds, seed=7, frames=6, options=SimOptions(osm=str(LONDON), map_params=MapParams(level="1")))
    assert json.loads((ds / "map.json").read_text())["level"] == "1"
    assert _reconstruct(ds, tmp_path / "l1.zarr") == 0
    assert main(["store", "info", str(tmp_path / "l1.zarr"), "--json"]) == 0
    capsys.readouterr()
    assert main(["geometry", str(LONDON), "--out", str(tmp_path / "l0.zarr")]) == 0  # the lowest level: 0
    capsys.readouterr()
    assert _reconstruct(ds, tmp_path / "l0.zarr") == 2
    _one_line(capsys, "holds level 0 of the map; the dataset was recorded on level 1")


def test_two_sequences_merge_as_one_reconstruction(tmp_path, capsys):
    from parkingtwin.tiles.store import TileStore

    a, b = tmp_path / "a", tmp_path / "b"
    generate("tiny", a, seed=2, frames=8)
    generate("tiny", b, seed=3, frames=8)
    for ds, store in ((a, "a.zarr"), (b, "b.zarr"), (a, "ab.zarr"), (b, "ab.zarr")):
        assert _reconstruct(ds, tmp_path / store) == 0
    capsys.readouterr()
    assert main(["store", "merge", str(tmp_path / "a.zarr"), str(tmp_path / "b.zarr"), "--json"]) == 0
    merged, both = TileStore.open(tmp_path / "a.zarr"), TileStore.open(tmp_path / "ab.zarr")
    fused = 0
    for t in both.tiles:
        x, y = merged.load_state(t), both.load_state(t)
        assert x.log.frames == y.log.frames
        for u, v in ((x.floor, y.floor), (x.wall, y.wall), (x.ceiling, y.ceiling)):
            scale = max(float(v.abs().max()), 1e-9)
            assert float((u - v).abs().max()) <= 1e-5 * scale
        fused += len(y.log) > 0
    assert fused > 0
    before = {t: merged.state_info(t).get("version") for t in merged.tiles}
    capsys.readouterr()
    assert main(["store", "merge", str(tmp_path / "a.zarr"), str(tmp_path / "b.zarr")]) == 2  # the same frames again
    _one_line(capsys, "b.zarr", "are in both stores", "count them twice")
    assert {t: TileStore.open(tmp_path / "a.zarr").state_info(t).get("version") for t in merged.tiles} == before

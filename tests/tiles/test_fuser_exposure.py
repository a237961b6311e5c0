"""Frames as a camera records them (no exposure.txt, no vignette.png) fuse to the same twin whatever the camera's
exposure: the self-calibration (parkingtwin/selfcal.py) in the fuser and in reconstruct."""

import json
import shutil

import cv2
import numpy as np
import pytest

from parkingtwin.cli import main
from parkingtwin.fusion import CHANNELS
from parkingtwin.selfcal import decode_u8, srgb_encode
from parkingtwin.sim import generate
from parkingtwin.tiles.store import TileStore

_W, _WL = CHANNELS.index("w"), CHANNELS.index("w_L")


@pytest.fixture(scope="module")
def raw_pair(tmp_path_factory):
    """The same frames as recorded (the sim's photometric files removed) and taken 0.6 stops brighter."""
    root = tmp_path_factory.mktemp("exposure")
    seq = root / "seq"
    generate("tiny", seq, seed=6, frames=24)
    truth = {line.split()[0]: float(line.split()[1]) for line in (seq / "exposure.txt").read_text().splitlines()
             if not line.startswith("#")}
    raw, bright = root / "raw", root / "bright"
    for out in (raw, bright):
        shutil.copytree(seq, out)
        (out / "exposure.txt").unlink()
        (out / "vignette.png").unlink()
    for png in (bright / "color").glob("*.png"):
        rgb = cv2.imread(str(png))
        lit = srgb_encode(decode_u8(rgb) * np.float32(2.0 ** 0.6))
        cv2.imwrite(str(png), np.rint(lit * 255).astype(np.uint8))
    return raw, bright, truth


def _fuse(dataset, store, tmp_path, capsys, estimate: bool = True) -> dict:
    params = tmp_path / f"p{estimate}.toml"
    params.write_text(f"[exposure]\nestimate = {str(estimate).lower()}\n")
    assert main(["reconstruct", str(dataset), "--store", str(store), "--params", str(params), "--json",
                 "--out", str(tmp_path / f"{store.name}.glb")]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def _floor_L(store) -> dict:
    s = TileStore.open(store)
    out = {}
    for t in s.tiles:
        acc = s.load_state(t).floor
        seen = acc[_W] > 0.5
        out[t] = (seen.numpy(), (acc[_WL] / acc[_W].clamp(min=1e-9)).numpy())
    return out


def _median_gap(a: dict, b: dict) -> float:
    gaps = [np.abs(a[t][1] - b[t][1])[a[t][0] & b[t][0]] for t in a]
    return float(np.median(np.concatenate(gaps)))


def test_the_twin_does_not_depend_on_the_cameras_exposure(raw_pair, tmp_path, capsys):
    raw, bright, truth = raw_pair
    got = _fuse(raw, tmp_path / "raw.zarr", tmp_path, capsys)
    _fuse(bright, tmp_path / "bright.zarr", tmp_path, capsys)
    ex = got["exposure"]
    assert ex["frames"] == 24 and ex["estimated"] >= 18  # the others share too little with the twin: held
    # the estimates follow the camera's auto-exposure (the sim's own record of it), up to the reference
    est = np.array([ex["ev"][n] for n in sorted(ex["ev"])])
    true = np.array([truth[n] for n in sorted(ex["ev"])])
    assert np.abs((est - est[0]) - (true - true[0])).max() < 0.05
    assert 0.55 < ex["vignette_corner"] < 0.75  # the sim's lens: 0.65 at the corner
    gap = _median_gap(_floor_L(tmp_path / "raw.zarr"), _floor_L(tmp_path / "bright.zarr"))
    _fuse(raw, tmp_path / "raw_off.zarr", tmp_path, capsys, estimate=False)
    _fuse(bright, tmp_path / "bright_off.zarr", tmp_path, capsys, estimate=False)
    off = _median_gap(_floor_L(tmp_path / "raw_off.zarr"), _floor_L(tmp_path / "bright_off.zarr"))
    assert gap < 0.5 and off > 5.0, (gap, off)  # L*: the same twin; without the estimate, 0.6 stops apart


def test_a_frame_that_gives_its_exposure_is_not_estimated(raw_pair, tmp_path, capsys):
    raw, _, _ = raw_pair
    got = _fuse(raw.parent / "seq", tmp_path / "cal.zarr", tmp_path, capsys)
    assert got["exposure"] is None  # exposure.txt gives every frame's
    assert "prior_gain" not in TileStore.open(tmp_path / "cal.zarr").attrs  # a calibrated twin keeps its priors

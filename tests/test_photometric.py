"""Photometric calibration: a frame's exposure and the lens vignetting undone at the reader, bad files refused."""

import cv2
import numpy as np
import pytest

from parkingtwin.cli import main
from parkingtwin.datasets import IcparkDataset
from parkingtwin.errors import InputError
from parkingtwin.photometric import read_photometric, write_photometric
from parkingtwin.sim import generate


def _linear(rgb: np.ndarray) -> np.ndarray:
    x = rgb / 255.0
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def test_exposure_and_vignette_are_undone(tmp_path):
    vig = np.ones((4, 6), np.float32)
    vig[:, 0] = 0.5  # the left column loses half its light
    write_photometric(tmp_path, {"0000": 1.0, "0001": -1.0}, vig)
    p = read_photometric(tmp_path, ["0000", "0001"], (4, 6))
    rgb = np.full((4, 6, 3), 120, np.uint8)
    bright, dark = _linear(p.correct(rgb, "0000")), _linear(p.correct(rgb, "0001"))
    lin = _linear(rgb)
    assert np.allclose(bright[:, 1:], lin[:, 1:] / 2, rtol=0.01)  # one stop over: halved
    assert np.allclose(dark[:, 1:], lin[:, 1:] * 2, rtol=0.01)  # one stop under: doubled
    assert np.allclose(bright[:, 0], lin[:, 0], rtol=0.01)  # halved, and the vignette's half given back
    assert read_photometric(tmp_path / "nothing", [], (4, 6)) is None


@pytest.mark.parametrize("text, fault", [("0000 fast\n", "finite EV"), ("0000 nan\n", "finite EV"),
                                         ("0000 1 2\n", "finite EV"), ("0007 0.5\n", "has no pose")])
def test_bad_exposure_files(tmp_path, text, fault):
    (tmp_path / "exposure.txt").write_text("# ok\n0000 0.25\n" + text)
    with pytest.raises(InputError, match=fault) as e:
        read_photometric(tmp_path, ["0000", "0001"], (4, 6))
    assert "exposure.txt:3" in str(e.value)


def test_bad_vignettes(tmp_path):
    cv2.imwrite(str(tmp_path / "vignette.png"), np.full((4, 5), 65535, np.uint16))
    with pytest.raises(InputError, match="frames' size"):
        read_photometric(tmp_path, [], (4, 6))
    cv2.imwrite(str(tmp_path / "vignette.png"), np.zeros((4, 6), np.uint16))
    with pytest.raises(InputError, match="below 1 %"):
        read_photometric(tmp_path, [], (4, 6))


def test_sim_calibration_brings_frames_to_the_reference(tmp_path, capsys):
    out = tmp_path / "ds"
    generate("tiny", out, seed=4, frames=6)
    assert (out / "exposure.txt").exists() and (out / "vignette.png").exists()
    raw, fixed = IcparkDataset(out, photometric=False), IcparkDataset(out)
    err_raw = err_fixed = 0.0
    for i in range(len(raw)):
        static = cv2.imread(str(out / "gt" / "static" / f"{raw.names[i]}.png"))[:, :, ::-1].astype(float)
        off = ~(cv2.imread(str(out / "gt" / "mask" / f"{raw.names[i]}.png"), cv2.IMREAD_UNCHANGED) > 0)
        err_raw += np.abs(raw.frame(i).rgb.astype(float) - static)[off].mean()
        err_fixed += np.abs(fixed.frame(i).rgb.astype(float) - static)[off].mean()
    assert err_fixed < 0.6 * err_raw  # the GT static views are at the reference exposure, without vignetting
    (out / "exposure.txt").write_text("0000 +inf\n")
    assert main(["reconstruct", str(out), "--store", str(tmp_path / "s.zarr")]) == 2
    assert "exposure.txt:1" in capsys.readouterr().err

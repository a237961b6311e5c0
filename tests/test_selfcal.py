"""Photometric self-calibration: exposures against the twin, vignetting from pairs of views, the correction."""

import numpy as np
import pytest

from parkingtwin.camera import Intrinsics
from parkingtwin.params import ExposureParams
from parkingtwin.selfcal import (
    LUMA,
    CameraCalibration,
    VignetteFit,
    at_exposure,
    decode_u8,
    srgb_decode,
    srgb_encode,
    vignette_basis,
)

_K = Intrinsics(160.0, 160.0, 160.0, 90.0, 320, 180)


def _twin_and_frame(ev: np.ndarray, n: int = 6000, outliers: float = 0.2, seed: int = 0, noise: float = 0.03):
    """A twin's luminance and sRGB means of n samples and a frame's noisy colours of them taken at exposure ``ev``
    (3,), a share of them ``outliers`` (a car the mask missed: another colour entirely)."""
    rng = np.random.default_rng(seed)
    lin = rng.uniform(0.03, 0.5, (n, 3)).astype(np.float32)
    twin_srgb = srgb_encode(lin)
    twin = np.column_stack([srgb_decode(twin_srgb) @ LUMA, twin_srgb])  # as fusion has it
    seen = lin * np.exp2(ev).astype(np.float32) * (1 + rng.normal(0, noise, (n, 3))).astype(np.float32)
    bad = rng.random(n) < outliers
    seen[bad] = rng.uniform(0.0, 0.9, (int(bad.sum()), 3))
    return twin, srgb_encode(seen)


def test_a_frames_exposure_is_found_against_the_twin_despite_outliers():
    cal = CameraCalibration(ExposureParams())
    twin, frame = _twin_and_frame(np.full(3, 0.8))
    got = cal.estimate(frame, np.zeros(len(frame), bool), twin[:, :1], 0.2)
    assert got.source == "estimated" and got.ev == pytest.approx(np.full(3, 0.8), abs=0.02)
    per = CameraCalibration(ExposureParams(per_channel=True))
    twin, frame = _twin_and_frame(np.array([0.8, 0.5, 1.1]), seed=1)
    got = per.estimate(frame, np.zeros(len(frame), bool), twin, 0.2)
    assert got.ev == pytest.approx([0.8, 0.5, 1.1], abs=0.05)


def test_a_noisier_frame_than_the_twin_is_not_judged_darker():
    # the twin's means hold little noise, the frame's colours much (a dark frame's gain); zero-mean noise in linear
    # light averages out in a ratio of luminance sums, where a mean of L* (concave) read this frame 0.007 stops
    # darker, and carry that along every frame after it
    cal = CameraCalibration(ExposureParams(max_samples=100_000))
    twin, frame = _twin_and_frame(np.zeros(3), n=60_000, outliers=0.0, seed=4, noise=0.15)
    assert cal.estimate(frame, np.zeros(len(frame), bool), twin[:, :1], 0.2).ev == pytest.approx(np.zeros(3),
                                                                                                 abs=0.003)


def test_a_dark_zone_is_compared_at_the_cameras_exposure_not_the_twins_reference():
    # the twin holds a dark zone at its reference (L* 10 to 30), the camera sees it three stops up, mid-range, just
    # after a frame at the reference (an auto-exposure jump): it is compared there, not held for the twin's samples
    # being dark, nor for the last frame's exposure
    cal = CameraCalibration(ExposureParams())
    cal.estimate(np.full((10, 3), 0.5, np.float32), np.zeros(10, bool), np.full((10, 1), np.nan, np.float32), 0.18)
    rng = np.random.default_rng(5)
    lin = rng.uniform(0.003, 0.06, (6000, 3)).astype(np.float32)
    twin = (srgb_decode(srgb_encode(lin)) @ LUMA)[:, None]
    frame = srgb_encode(lin * np.float32(8.0) * (1 + rng.normal(0, 0.03, (6000, 3))).astype(np.float32))
    got = cal.estimate(frame, np.zeros(len(frame), bool), twin[:, :1], 0.0)
    assert got.source == "estimated" and got.ev == pytest.approx(np.full(3, 3.0), abs=0.03)


def test_without_enough_shared_the_first_frame_sets_the_reference_and_later_ones_keep_the_last():
    p = ExposureParams()
    cal = CameraCalibration(p)
    none = np.full((10, 1), np.nan, np.float32)
    first = cal.estimate(np.full((10, 3), 0.5, np.float32), np.zeros(10, bool), none, mean_luminance=0.36)
    assert first.source == "reference" and first.ev == pytest.approx(np.ones(3))  # 0.36 is 18 % grey one stop up
    twin, frame = _twin_and_frame(np.full(3, -0.4), seed=2)
    assert cal.estimate(frame, np.zeros(len(frame), bool), twin[:, :1], 0.1).ev == pytest.approx(np.full(3, -0.4),
                                                                                                  abs=0.02)
    held = cal.estimate(frame[:50], np.zeros(50, bool), twin[:50, :1], 0.1)
    assert held.source == "held" and held.ev == pytest.approx(np.full(3, -0.4), abs=0.02)


def test_clipped_observations_are_not_compared():
    cal = CameraCalibration(ExposureParams())
    twin, frame = _twin_and_frame(np.full(3, 0.5), outliers=0.0, seed=3)
    clipped = np.zeros(len(frame), bool)
    clipped[: len(frame) // 2] = True
    frame[clipped] = 1.0  # what a sensor gives past its top: nothing of the gain
    assert cal.estimate(frame, clipped, twin[:, :1], 0.2).ev == pytest.approx(np.full(3, 0.5), abs=0.02)


def _lens(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """A lens' fall-off that is not the polynomial's own form: radial in pixels, cos^4-like."""
    r2 = (x * _K.width / 2) ** 2 + (y * _K.height / 2) ** 2
    return (1.0 / (1.0 + r2 / (2.2 * _K.fx) ** 2)) ** 2


def _plane_frames(n: int, seed: int = 0):
    """Frames of a textured wall 6 m ahead (world z = 6) from a camera moving sideways and forward, auto-exposed
    at random, through :func:`_lens`: (rgb, usable, depth, T_wc) each."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:_K.height, 0:_K.width].astype(np.float32)
    x, y = (u - _K.cx) / (_K.width / 2), (v - _K.cy) / (_K.height / 2)
    lens = _lens(x, y)
    out = []
    for k in range(n):
        T = np.eye(4)
        T[:3, 3] = (0.12 * k, 0.03 * k, 0.08 * k)
        z = np.full((_K.height, _K.width), 6.0 - T[2, 3], np.float32)
        X, Y = T[0, 3] + (u - _K.cx) / _K.fx * z, T[1, 3] + (v - _K.cy) / _K.fy * z
        albedo = 0.08 + 0.3 * (1 + np.sin(2.1 * X) * np.cos(1.3 * Y)) / 2 + 0.05 * np.sin(7.0 * X + 3.0 * Y)
        lin = albedo[..., None] * lens[..., None] * np.float32(2.0 ** rng.uniform(-0.7, 0.7))
        rgb = np.clip(np.rint(srgb_encode(lin) * 255), 0, 255).astype(np.uint8).repeat(3, 2)[..., :3]
        out.append((rgb, np.ones(z.shape, bool), z, T))
    return out


def test_the_vignetting_is_found_from_pairs_of_views():
    fit = VignetteFit(ExposureParams(vignette_min_cell=100.0))
    for rgb, usable, depth, T in _plane_frames(30):
        fit.observe(rgb, usable, depth, _K, T)
    assert fit.coef.any()
    for x, y in ((1.0, 1.0), (1.0, 0.0), (0.0, 1.0), (0.5, 0.5)):
        got = 2.0 ** float(vignette_basis(np.array([x]), np.array([y]))[0] @ fit.coef)
        assert got == pytest.approx(float(_lens(np.array(x), np.array(y))), abs=0.02), (x, y)


def test_nothing_is_fitted_from_frames_that_never_overlap():
    fit = VignetteFit(ExposureParams())
    for rgb, usable, depth, T in _plane_frames(12):
        T = T.copy()
        T[0, 3] *= 400  # 48 m apart: no point is seen twice
        fit.observe(rgb, usable, depth, _K, T)
    assert not fit.coef.any()


def test_the_correction_undoes_exposure_and_vignetting():
    cal = CameraCalibration(ExposureParams())
    cal.vignetting.coef = np.array([-0.3, -0.2, 0.0, 0.0, 0.0])  # log2 V: half a stop down at the corner
    px = np.array([0, _K.width * _K.height // 2 + _K.width // 2, _K.width * _K.height - 1])  # corner, centre, corner
    rgb = np.full((3, 3), 100, np.uint8)
    got = srgb_decode(cal.correct(rgb, px, _K, np.full(3, 1.0)))
    lin = decode_u8(rgb)
    assert got[1] == pytest.approx(lin[1] / 2, rel=0.005)  # the centre: one stop down, no vignetting
    assert got[0] == pytest.approx(lin[0] / 2 * 2.0 ** 0.5, rel=0.01)  # pixel 0 is the corner (x = y = -1)
    assert srgb_decode(at_exposure(rgb, -1.0)) == pytest.approx(lin * 2, rel=0.005)


def test_the_vignetting_by_rows_and_columns_is_the_basis_at_every_pixel():
    from parkingtwin.camera import Intrinsics
    from parkingtwin.selfcal import _log2_vignette, normalised_xy, vignette_basis

    K = Intrinsics(fx=300.0, fy=300.0, cx=317.3, cy=181.9, width=640, height=360)
    coef = np.array([-0.31, -0.22, 0.013, 0.021, -0.009])
    x, y = normalised_xy(np.arange(K.width * K.height), K)
    assert np.allclose(_log2_vignette(K, coef), vignette_basis(x, y) @ coef, atol=1e-6)

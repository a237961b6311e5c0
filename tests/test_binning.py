"""Binning wide frames to the fusion's working width: block means, depth holes left out, the camera of the blocks."""

import numpy as np

from parkingtwin.binning import bin_factor, bin_frame, bin_mask, unbin_mask
from parkingtwin.camera import Intrinsics


def test_bin_factor():
    assert [bin_factor(w, 640) for w in (320, 640, 641, 1280, 1920)] == [1, 1, 2, 2, 3]
    assert bin_factor(1280, 0) == 1  # 0: never bin


def test_blocks_average_colour_and_observed_depth():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (7, 9, 3), dtype=np.uint8)  # 7 x 9: a last row and column that fill no block
    depth = rng.uniform(1, 5, (7, 9)).astype(np.float32)
    depth[0, 0] = depth[1, 1] = 0  # block (0, 0) has two holes
    depth[2:4, 2:4] = 0  # block (1, 1) has nothing observed
    K = Intrinsics(8.0, 8.0, 4.0, 3.0, 9, 7)
    c, d, Kb = bin_frame(rgb, depth, K, 2)
    assert c.shape == (3, 4, 3) and d.shape == (3, 4) and (Kb.width, Kb.height) == (4, 3)
    block = rgb[2:4, 4:6].reshape(-1, 3).astype(float).mean(0)
    assert np.all(np.abs(c[1, 2] - block) <= 0.5 + 1e-6)
    assert np.isclose(d[0, 0], (depth[0, 1] + depth[1, 0]) / 2, atol=1e-5)
    assert d[1, 1] == 0
    assert np.isclose(d[2, 3], depth[4:6, 6:8].mean(), atol=1e-5)


def test_binned_camera_sees_the_block_centres():
    K = Intrinsics.zed(1280, 720)
    for b in (2, 3):
        _, _, Kb = bin_frame(np.zeros((720, 1280, 3), np.uint8), np.zeros((720, 1280), np.float32), K, b)
        X = np.array([[1.3, -0.7, 4.0], [-2.0, 0.4, 9.5]])  # points in the camera frame
        u, v = K.fx * X[:, 0] / X[:, 2] + K.cx, K.fy * X[:, 1] / X[:, 2] + K.cy
        ub, vb = Kb.fx * X[:, 0] / X[:, 2] + Kb.cx, Kb.fy * X[:, 1] / X[:, 2] + Kb.cy
        # block j spans pixels b j .. b j + b - 1 of the frame: its centre is b j + (b - 1) / 2
        assert np.allclose(b * ub + (b - 1) / 2, u) and np.allclose(b * vb + (b - 1) / 2, v)


def test_masks_to_blocks_and_back():
    m = np.zeros((5, 7), bool)
    m[1, 2] = True
    small = bin_mask(m, 2)
    assert small.shape == (2, 3) and small[0, 1] and small.sum() == 1
    back = unbin_mask(small, 2, m.shape)
    assert back.shape == m.shape and back[:2, 2:4].all() and back.sum() == 4

"""Evaluation metrics: vehicle residue tolerates resampling but not a vehicle's colour; PSNR over many views."""

import numpy as np
import pytest

from parkingtwin.eval.metrics import PsnrSum, psnr, vehicle_residue


def test_residue_ignores_a_line_one_pixel_off():
    gt = np.full((40, 40, 3), 120, np.uint8)
    gt[:, 20] = (230, 200, 40)  # a thin yellow line
    twin = np.roll(gt, 1, axis=1)
    floor = np.ones((40, 40), bool)
    assert vehicle_residue(twin, gt, floor) == (0, 1600)


def test_residue_counts_a_vehicle_left_on_the_floor():
    gt = np.full((40, 40, 3), 120, np.uint8)
    twin = gt.copy()
    twin[10:20, 10:30] = (180, 20, 20)  # a red car's colour under where it stood
    floor = np.zeros((40, 40), bool)
    floor[5:25] = True
    assert vehicle_residue(twin, gt, floor) == (200, 800)


def test_psnr_summed_over_views_is_the_psnr_of_them_all():
    """Adding views one by one gives the PSNR of their colours concatenated (nothing kept); views of different
    sizes weigh by their pixels; nothing added scores 0 dB; colours of different shapes are refused."""
    rng = np.random.default_rng(3)
    views = [(rng.integers(0, 256, (n, 3), dtype=np.uint8), rng.integers(0, 256, (n, 3), dtype=np.uint8))
             for n in (5, 1000, 77)]
    views.append((np.full((50, 3), 200, np.uint8), np.full((50, 3), 201, np.uint8)))
    total = PsnrSum()
    assert total.psnr() == 0.0
    for a, b in views:
        total.add(a, b)
    whole = psnr(np.concatenate([a for a, _ in views]), np.concatenate([b for _, b in views]))
    assert abs(total.psnr() - whole) < 1e-9 and total.n == 3 * 1132
    same = PsnrSum()
    same.add(views[3][0], views[3][0])
    assert same.psnr() == psnr(views[3][0], views[3][0])  # identical: the 1e-12 floor, as psnr
    with pytest.raises(ValueError, match="shapes"):
        total.add(views[0][0], views[1][0])

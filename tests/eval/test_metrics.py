"""Evaluation metrics: vehicle residue tolerates resampling but not a vehicle's colour."""

import numpy as np

from parkingtwin.eval.metrics import vehicle_residue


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

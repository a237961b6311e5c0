"""Inferred colours for never-seen texels: seen texels kept, the rest from their gain over the prior nearby."""

import numpy as np
import pytest
import torch

from parkingtwin.inpaint import infer_unseen, push_pull
from parkingtwin.texels import TexelState


def test_push_pull_keeps_the_known_and_fills_from_the_nearest():
    values = torch.zeros((1, 64, 64))
    values[0, :, :32], values[0, :, 32:] = 10.0, 50.0
    known = torch.zeros((64, 64), dtype=torch.bool)
    known[::4, ::4] = True  # sparse samples of two halves
    out = push_pull(values, known)
    assert torch.equal(out[0][known], values[0][known])
    assert (out[0, :, :28] - 10).abs().max() < 1e-4 and (out[0, :, 36:] - 50).abs().max() < 1e-4
    assert 10 < float(out[0, 30, 31]) < 50  # between the halves, between their values
    nothing = torch.zeros((64, 64), dtype=torch.bool)
    assert torch.equal(push_pull(values, nothing), values)
    with pytest.raises(ValueError, match="expected"):
        push_pull(values, known[:10])


def test_inferred_texels_keep_the_priors_markings_under_the_seen_light():
    prior = np.full((80, 80, 3), 132, np.uint8)
    prior[:, 40:44] = 232  # a painted line the map knows
    seen_colour = np.array([66, 66, 64], np.uint8)  # the lot is half as bright as the prior's grey
    image = prior.copy()
    state = np.zeros((80, 80), np.uint8)
    state[:20, :36] = TexelState.OBSERVED
    state[20:30, :36] = TexelState.FALLBACK
    image[:30, :36] = seen_colour
    out, st = infer_unseen(image, state, prior)
    assert np.array_equal(out[:30, :36], image[:30, :36]) and np.array_equal(st[:30, :36], state[:30, :36])
    assert (st[30:] == TexelState.INFERRED).all()
    assert np.abs(out[60, 10].astype(int) - seen_colour).max() <= 2  # the floor under the seen light
    line = out[60, 41].astype(int)
    assert np.abs(line - 232 * seen_colour.astype(int) / 132).max() <= 2  # the line under the same gain
    # nothing seen: the prior stands, no texel claimed inferred
    out, st = infer_unseen(prior, np.zeros((80, 80), np.uint8), prior)
    assert np.array_equal(out, prior) and not st.any()
    out, st = infer_unseen(prior, np.zeros((80, 80), np.uint8), (200, 200, 200))
    assert np.array_equal(out, prior)


def test_along_rows_a_walls_band_runs_on_where_it_was_not_seen():
    """A wall laid out with its rows at one height: the paint band seen on one stretch is carried along the wall
    into the stretch no frame saw, the plain rows stay plain, and rows never seen take the nearest seen row's."""
    prior = (200, 200, 200)
    grey, green = np.array([150, 150, 150], np.uint8), np.array([60, 150, 110], np.uint8)
    image = np.full((40, 200, 3), 200, np.uint8)
    state = np.zeros((40, 200), np.uint8)
    image[5:, :50] = grey
    image[8:20, :50] = green  # the band (24 cm of 2 cm texels), seen on the first stretch only
    state[5:, :50] = TexelState.OBSERVED  # rows 0-4 (the foot, behind cars): never seen
    out, st = infer_unseen(image, state, prior, along_rows=True)
    assert np.array_equal(out[:, :50][state[:, :50] > 0], image[:, :50][state[:, :50] > 0])
    assert (st[:, 50:] == TexelState.INFERRED).all() and (st[:5] == TexelState.INFERRED).all()
    assert np.abs(out[14, 180].astype(int) - green).max() <= 3
    assert np.abs(out[30, 180].astype(int) - grey).max() <= 3
    assert np.abs(out[1, 120].astype(int) - grey).max() <= 3
    # filled from every side, the band is lost in the wall's mean far from where it was seen
    flat, _ = infer_unseen(image, state, prior)
    assert np.abs(flat[14, 180].astype(int) - green).max() > 10

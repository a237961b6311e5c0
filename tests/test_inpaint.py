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

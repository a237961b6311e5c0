"""Seam detection and bilateral smoothing keep material edges."""

import torch

from parkingtwin.seams import SeamParams, seam_mask, seam_smooth


def test_seam_smoothing_keeps_material_edges():
    torch.manual_seed(0)
    H = W = 60
    rgb = torch.full((H, W, 3), 0.5)
    rgb[:, 30:] = 0.53  # an illumination seam: a small step
    rgb[:, 30:] += 0.05 * torch.randn(H, W - 30, 1).expand(-1, -1, 3)  # with noise that makes its variance high
    rgb[20:26, :] = 0.95  # a painted line: a real material edge
    valid = torch.ones(H, W, dtype=torch.bool)
    p = SeamParams()
    mask = seam_mask(rgb, valid, p)
    assert mask[:, 31:].float().mean() > 0.5 and not mask[40:, :28].any()
    out = seam_smooth(rgb, valid, 0.02, p)
    noisy = slice(40, 60), slice(32, 60)
    assert out[noisy].std() < 0.85 * rgb[noisy].std()
    assert torch.allclose(out[22, 5:25], rgb[22, 5:25], atol=2 / 255)  # the line stays white
    assert torch.allclose(out[10, :28], rgb[10, :28])  # flat regions are untouched

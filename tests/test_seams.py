"""Seam detection and bilateral smoothing keep material edges."""

import math

import torch

from parkingtwin.seams import SeamParams, seam_mask, seam_radius, seam_smooth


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


def _bilateral(rgb: torch.Tensor, valid: torch.Tensor, y: int, x: int, texel_m: float, p: SeamParams) -> torch.Tensor:
    """The paper's filter at one texel, written out: valid neighbours within the window, spatial times range weight."""
    r = seam_radius(p, texel_m)
    H, W, _ = rgb.shape
    num, den = torch.zeros(3, dtype=torch.float64), 0.0
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            yy, xx = y + dy, x + dx
            if not (0 <= yy < H and 0 <= xx < W) or not valid[yy, xx]:
                continue
            n, c = rgb[yy, xx].double(), rgb[y, x].double()
            w = math.exp(-((dx * texel_m) ** 2 + (dy * texel_m) ** 2) / (2 * p.sigma_s_m ** 2)
                         - float(((n - c) ** 2).sum()) / (2 * (p.sigma_c / 255.0) ** 2))
            num, den = num + w * n, den + w
    return (num / den).float()


def test_seam_smoothing_is_the_bilateral_filter():
    """The vectorised filter (gathers, expanded range term, chunks) gives the direct form's colours, near the grid's
    edges and beside invalid texels too."""
    torch.manual_seed(1)
    H, W = 40, 50
    rgb = (0.4 + 0.1 * torch.randn(H, W, 3)).clamp(0, 1)
    valid = torch.rand(H, W) > 0.2
    p = SeamParams(chunk=7)  # several chunks
    mask = torch.zeros(H, W, dtype=torch.bool)
    picks = [(0, 0), (1, 48), (39, 3), (20, 25), (38, 49), (10, 12), (25, 40)]
    for y, x in picks:
        mask[y, x] = bool(valid[y, x]) or mask[y, x]
    out = seam_smooth(rgb, valid, 0.02, p, mask)
    for y, x in picks:
        want = _bilateral(rgb, valid, y, x, 0.02, p) if mask[y, x] else rgb[y, x]
        assert torch.allclose(out[y, x], want, atol=1e-5), (y, x, out[y, x], want)
    assert torch.equal(out[~mask], rgb[~mask])

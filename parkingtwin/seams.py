"""Seams: where the colour varies strongly between neighbouring samples, a bilateral filter smooths it.

The paper: per-vertex colour variance over adjacent faces; above 100 (RGB 0..255 units) a bilateral filter
(sigma_s 0.1 m, sigma_c 15) smooths the sample without crossing real material edges. On a texel grid the
neighbourhood is the 3 x 3 texels around a sample.
"""

from __future__ import annotations

import math
import torch
import torch.nn.functional as F

from .params import SeamParams  # with the other parameters, for one TOML file

__all__ = ["SeamParams", "seam_mask", "seam_smooth"]


def _box_mean(x: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean over the valid texels of each 3 x 3 neighbourhood. x: (C, H, W); valid: (H, W)."""
    v = valid.float()[None, None]
    num = F.avg_pool2d((x * valid.float())[None], 3, 1, 1, count_include_pad=False)
    den = F.avg_pool2d(v, 3, 1, 1, count_include_pad=False)
    return (num / den.clamp_min(1e-12))[0], den[0, 0]


def seam_mask(rgb: torch.Tensor, valid: torch.Tensor, params: SeamParams = SeamParams()) -> torch.Tensor:
    """(H, W) bool: valid texels whose 3 x 3 colour variance exceeds the threshold.

    Args:
        rgb: (H, W, 3) sRGB in [0, 1]. valid: (H, W) bool, observed texels.
    """
    x = rgb.permute(2, 0, 1) * 255.0
    mean, _ = _box_mean(x, valid)
    mean_sq, _ = _box_mean(x * x, valid)
    var = (mean_sq - mean * mean).clamp_min(0).mean(0)
    return valid & (var > params.variance_threshold)


def seam_smooth(rgb: torch.Tensor, valid: torch.Tensor, texel_m: float, params: SeamParams = SeamParams(),
                mask: torch.Tensor | None = None) -> torch.Tensor:
    """Bilateral smoothing of the seam texels of a texel grid.

    Args:
        rgb: (H, W, 3) sRGB in [0, 1]. valid: (H, W) bool. texel_m: texel spacing in metres.
        mask: texels to smooth (default :func:`seam_mask`); only valid texels take part as neighbours.

    Returns:
        (H, W, 3): ``rgb`` with the seam texels replaced by their bilateral average.
    """
    if mask is None:
        mask = seam_mask(rgb, valid, params)
    rows, cols = torch.nonzero(mask, as_tuple=True)
    out = rgb.clone()
    if len(rows) == 0:
        return out
    H, W, _ = rgb.shape
    r = max(1, int(math.ceil(params.radius_sigmas * params.sigma_s_m / texel_m)))
    d = torch.arange(-r, r + 1, device=rgb.device)
    dy, dx = torch.meshgrid(d, d, indexing="ij")
    dy, dx = dy.reshape(-1), dx.reshape(-1)
    spatial = torch.exp(-((dx * texel_m) ** 2 + (dy * texel_m) ** 2).float() / (2 * params.sigma_s_m ** 2))
    inv_c = 1.0 / (2 * (params.sigma_c / 255.0) ** 2)
    for s in range(0, len(rows), params.chunk):
        y, x = rows[s:s + params.chunk, None] + dy, cols[s:s + params.chunk, None] + dx
        inside = (y >= 0) & (y < H) & (x >= 0) & (x < W)
        y, x = y.clamp(0, H - 1), x.clamp(0, W - 1)
        nb = rgb[y, x]  # (k, window, 3)
        centre = rgb[rows[s:s + params.chunk], cols[s:s + params.chunk]][:, None]
        w = spatial * torch.exp(-((nb - centre) ** 2).sum(-1) * inv_c) * (inside & valid[y, x])
        out[rows[s:s + params.chunk], cols[s:s + params.chunk]] = (w[..., None] * nb).sum(1) / w.sum(1, keepdim=True).clamp_min(1e-12)
    return out

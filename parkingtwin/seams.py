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

__all__ = ["SeamParams", "seam_mask", "seam_smooth", "seam_radius"]


def seam_radius(params: SeamParams, texel_m: float) -> int:
    """The bilateral filter's reach in texels: a changed texel changes the smoothed colours this far around it."""
    return max(1, int(math.ceil(params.radius_sigmas * params.sigma_s_m / texel_m)))


def _box_sum(a: torch.Tensor) -> torch.Tensor:
    """(C, H, W): the sum over each 3 x 3 neighbourhood, zeros outside the grid (separable: 4 shifted adds, 3x
    faster than ``avg_pool2d`` on the CPU for an 830 x 830 tile with its halo, the same on CUDA)."""
    p = F.pad(a[None], (1, 1, 1, 1))[0]
    rows = p[:, :-2] + p[:, 1:-1] + p[:, 2:]
    return rows[:, :, :-2] + rows[:, :, 1:-1] + rows[:, :, 2:]


def _box_mean(x: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean over the valid texels of each 3 x 3 neighbourhood, and their count. x: (C, H, W); valid: (H, W)."""
    v = valid.float()
    count = _box_sum(v[None])[0]
    return _box_sum(x * v) / count.clamp_min(1e-12), count


def seam_mask(rgb: torch.Tensor, valid: torch.Tensor, params: SeamParams = SeamParams()) -> torch.Tensor:
    """(H, W) bool: valid texels whose 3 x 3 colour variance exceeds the threshold.

    Args:
        rgb: (H, W, 3) sRGB in [0, 1]. valid: (H, W) bool, observed texels.
    """
    x = rgb.permute(2, 0, 1) * 255.0
    both, _ = _box_mean(torch.cat([x, x * x]), valid)  # the means of x and of x^2 in one pass
    mean, mean_sq = both[:3], both[3:]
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
    r = seam_radius(params, texel_m)
    d = torch.arange(-r, r + 1, device=rgb.device)
    dy, dx = torch.meshgrid(d, d, indexing="ij")
    dy, dx = dy.reshape(-1), dx.reshape(-1)
    log_spatial = -((dx * texel_m) ** 2 + (dy * texel_m) ** 2).float() / (2 * params.sigma_s_m ** 2)
    inv_c = 1.0 / (2 * (params.sigma_c / 255.0) ** 2)
    # padded by r with invalid texels, the window of a texel is its flat index plus fixed offsets: one gather, no
    # bounds checks; channels first, so that the window (not the 3 channels) is the inner, vectorised dimension
    # (with both, 3,789 seams of a 503 x 591 window: 31 ms against 57-142 ms with clamped 2D indices). The weight
    # is one exp of spatial + range terms, the range term expanded, -|n - c|^2 = 2 n.c - |n|^2 - |c|^2: colour and
    # -|n|^2 (-inf for an invalid neighbour) are gathered together, n.c and the weighted sums as three multiply-adds
    # (not einsum, whose batched matmul of 3-vectors cost a third more). 431,657 seams of 600 x 800: 1.3-1.7 s
    # against 2.0-2.3 s (benchmarks/RESULTS.md), within 3e-6 of the einsum form.
    Wp = W + 2 * r
    flat = F.pad(rgb.permute(2, 0, 1), (r, r, r, r)).reshape(3, -1)
    ok = F.pad(valid, (r, r, r, r)).reshape(-1)
    sq = (flat * flat).sum(0) * inv_c
    table = torch.cat([flat, torch.where(ok, -sq, -torch.inf)[None]])  # (4, padded texels)
    offsets = dy * Wp + dx
    centres = (rows + r) * Wp + cols + r
    for s in range(0, len(rows), params.chunk):
        at = centres[s:s + params.chunk]
        nb = table[:, at[:, None] + offsets]  # (4, k, window)
        c = flat[:, at] * (2 * inv_c)
        e = nb[3] + log_spatial - sq[at, None]
        for j in range(3):
            e += nb[j] * c[j, :, None]
        w = e.exp_()
        sums = torch.stack([(nb[j] * w).sum(1) for j in range(3)], 1)
        out[rows[s:s + params.chunk], cols[s:s + params.chunk]] = sums / w.sum(1, keepdim=True).clamp_min(1e-12)
    return out

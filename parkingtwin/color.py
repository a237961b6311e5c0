"""sRGB <-> CIELAB on torch tensors (kornia's conversions, D65), channel-last for per-sample work."""

from __future__ import annotations

import torch
from kornia.color import lab_to_rgb, rgb_to_lab

__all__ = ["srgb_to_lab", "lab_to_srgb"]


def srgb_to_lab(rgb: torch.Tensor) -> torch.Tensor:
    """(..., 3) sRGB in [0, 1] -> (..., 3) CIELAB (L* in [0, 100], a*, b* roughly [-128, 127])."""
    flat = rgb.reshape(-1, 3).T.reshape(1, 3, -1, 1)
    return rgb_to_lab(flat).reshape(3, -1).T.reshape(rgb.shape)


def lab_to_srgb(lab: torch.Tensor) -> torch.Tensor:
    """(..., 3) CIELAB -> (..., 3) sRGB clipped to [0, 1]."""
    flat = lab.reshape(-1, 3).T.reshape(1, 3, -1, 1)
    return lab_to_rgb(flat, clip=True).reshape(3, -1).T.reshape(lab.shape)

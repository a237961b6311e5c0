"""sRGB <-> CIELAB (D65), channel-last for per-sample work: kornia's on torch tensors, and OpenCV's on numpy
arrays where a frame's observations are converted (12x faster on the CPU)."""

from __future__ import annotations

import cv2
import numpy as np
import torch
from kornia.color import lab_to_rgb, rgb_to_lab

__all__ = ["lab_to_srgb", "srgb_luminance", "srgb_times", "srgb_to_lab", "srgb_to_lab_opencv"]


def srgb_to_lab(rgb: torch.Tensor) -> torch.Tensor:
    """(..., 3) sRGB in [0, 1] -> (..., 3) CIELAB (L* in [0, 100], a*, b* roughly [-128, 127])."""
    flat = rgb.reshape(-1, 3).T.reshape(1, 3, -1, 1)
    return rgb_to_lab(flat).reshape(3, -1).T.reshape(rgb.shape)


def lab_to_srgb(lab: torch.Tensor) -> torch.Tensor:
    """(..., 3) CIELAB -> (..., 3) sRGB clipped to [0, 1]."""
    flat = lab.reshape(-1, 3).T.reshape(1, 3, -1, 1)
    return lab_to_rgb(flat, clip=True).reshape(3, -1).T.reshape(lab.shape)


def srgb_to_lab_opencv(srgb: np.ndarray) -> np.ndarray:
    """(M, 3) float32 sRGB in [0, 1] -> (M, 3) float32 CIELAB (D65), by OpenCV.

    0.6 ms for 118,000 observations on 2 cores, where kornia took 7.5 ms (each timed alone). OpenCV tabulates the
    cube root: against kornia's conversion (which :func:`resolve` inverts) it differs by 0.09 L*, 0.06 a*, 0.05 b*
    on average and at most 0.5, well under a just-noticeable difference (about 1).
    """
    if len(srgb) == 0:  # a frame with no usable pixel (cv2 refuses an empty image)
        return np.zeros((0, 3), np.float32)
    rows = 16  # OpenCV converts rows in parallel: one long row would take one core
    pad = -len(srgb) % rows
    a = np.concatenate([srgb, np.zeros((pad, 3), np.float32)]) if pad else srgb
    lab = cv2.cvtColor(np.ascontiguousarray(a, np.float32).reshape(rows, -1, 3), cv2.COLOR_RGB2Lab)
    return lab.reshape(-1, 3)[:len(srgb)]


def _linear(rgb: torch.Tensor) -> torch.Tensor:
    """sRGB in [0, 1] -> linear light, float32, by the exact transfer function; a new tensor."""
    rgb = rgb.float()
    return torch.where(rgb <= 0.04045, rgb * (1 / 12.92), ((rgb + 0.055) * (1 / 1.055)).pow(2.4))


def srgb_luminance(rgb: torch.Tensor) -> torch.Tensor:
    """(M,) float32 relative luminance Y (linear, Rec. 709 weights) of sRGB ``rgb`` (M, 3) in [0, 1], by the exact
    transfer function (a tabulated L* is up to 0.01 stops off, unevenly between levels)."""
    lin = _linear(rgb)
    return lin @ torch.tensor([0.2126, 0.7152, 0.0722], dtype=lin.dtype, device=lin.device)


def srgb_times(rgb: torch.Tensor, gain: float) -> torch.Tensor:
    """(..., 3) sRGB in [0, 1] -> the same colours ``gain`` times brighter in linear light (an exposure ``gain``
    times longer), clipped to [0, 1]; ``rgb`` itself when ``gain`` is 1."""
    if gain == 1.0:
        return rgb
    lin = _linear(rgb).mul_(gain).clamp_(0, 1)
    out = torch.where(lin <= 0.0031308, lin * 12.92, 1.055 * lin.pow(1 / 2.4) - 0.055)
    return out.to(rgb.dtype)

"""M_tex accumulators: every sample's fusion state is a vector of sums, so frames commute and stores merge by adding.

Channels (``CHANNELS``), per surface sample, for weights ``w`` of one observation:

- ``w``, ``w_L``, ``w_a``, ``w_b``: LAB with plain weights (the paper's Cfg B)
- ``wg``, ``wg_L``: luminance with power-flattened weights ``w**gamma`` (gamma 0.5; the full system, Cfg C)
- ``w_R``, ``w_G``, ``w_B``: the sRGB baseline (Cfg A)
- ``n``: observation count
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from .color import lab_to_srgb, srgb_to_lab
from .params import FusionParams, WeightParams  # with the other parameters, for one TOML file

__all__ = ["CHANNELS", "C", "FusionParams", "WeightParams", "observation_sums", "accumulate", "resolve", "fusion_weights",
           "image_quality", "frame_weights", "colour_pixels"]

CHANNELS = ("w", "w_L", "w_a", "w_b", "wg", "wg_L", "w_R", "w_G", "w_B", "n")
C = len(CHANNELS)
_I = {name: k for k, name in enumerate(CHANNELS)}


def observation_sums(rgb: torch.Tensor, weight: torch.Tensor, params: FusionParams = FusionParams()) -> torch.Tensor:
    """Per-observation contributions to the accumulators.

    Args:
        rgb: (M, 3) sRGB in [0, 1]. weight: (M,) non-negative fusion weights.

    Returns:
        (M, C) float32 rows to add into the accumulators.
    """
    lab = srgb_to_lab(rgb.float())
    w = weight.float()
    wg = w.pow(params.gamma_L)
    return torch.stack([w, w * lab[:, 0], w * lab[:, 1], w * lab[:, 2], wg, wg * lab[:, 0],
                        w * rgb[:, 0], w * rgb[:, 1], w * rgb[:, 2], (w > 0).float()], 1)


def accumulate(acc: torch.Tensor, index: torch.Tensor, sums: torch.Tensor) -> None:
    """Add observation ``sums`` (M, C) into ``acc`` (C, K) at flat sample ``index`` (M,), in place; repeats add up."""
    acc.index_add_(1, index, sums.T.to(acc.dtype).contiguous())  # a contiguous source adds twice as fast


def resolve(acc: torch.Tensor, mode: str = "C") -> tuple[torch.Tensor, torch.Tensor]:
    """Colours from accumulators.

    Args:
        acc: (C, K). mode: ``A`` (sRGB average), ``B`` (LAB average), ``C`` (LAB, power-flattened luminance).

    Returns:
        rgb: (K, 3) sRGB in [0, 1] (0 where unobserved) and observed: (K,) bool.
    """
    if mode not in ("A", "B", "C"):
        raise ValueError(f"unknown fusion mode {mode!r} (A, B or C)")
    observed = acc[_I["w"]] > 0
    a = acc[:, observed]  # only observed samples are converted
    w = a[_I["w"]]
    if mode == "A":
        rgb = (a[[_I["w_R"], _I["w_G"], _I["w_B"]]] / w).T.clamp(0, 1)
    else:
        L = a[_I["w_L"]] / w if mode == "B" else a[_I["wg_L"]] / a[_I["wg"]]
        rgb = lab_to_srgb(torch.stack([L, a[_I["w_a"]] / w, a[_I["w_b"]] / w], 1))
    out = torch.zeros((acc.shape[1], 3), dtype=rgb.dtype, device=acc.device)
    out[observed] = rgb
    return out, observed


def fusion_weights(cos_incidence: torch.Tensor, distance: torch.Tensor, gradient: torch.Tensor, quality: float,
                   params: WeightParams = WeightParams()) -> torch.Tensor:
    """w = w_theta * w_d * w_q * w_g for (M,) observations.

    Args:
        cos_incidence: cosine between the surface normal and the direction to the camera. distance: metres.
        gradient: depth gradient at the pixel, metres per pixel. quality: the frame's q in [0, 1].
    """
    theta = torch.rad2deg(torch.arccos(cos_incidence.clamp(-1, 1)))
    a0, a1 = params.angle_full_deg, params.angle_zero_deg
    w_theta = torch.where(theta <= a0, torch.ones_like(theta),
                          torch.where(theta >= a1, torch.zeros_like(theta), 0.5 * (1 + torch.cos(torch.pi * (theta - a0) / (a1 - a0)))))
    w_d = 1.0 / (1.0 + (distance / params.distance_m) ** 2)
    g = gradient - params.gradient_m_per_px
    w_g = torch.where(g <= 0, torch.ones_like(g), torch.exp(-2.0 * g * g))
    return w_theta * w_d * w_g * float(quality) ** params.quality_power


def image_quality(gray: torch.Tensor, params: WeightParams = WeightParams()) -> float:
    """q in [0, 1] of one frame from its own pixels only (streaming: no whole-sequence normalisation).

    Sharpness ``1 - exp(-var(Laplacian) / sharp_scale)`` times exposure ``1 - 2 (share under 10 + share over 245)``.

    Args:
        gray: (H, W) float luminance in [0, 1].
    """
    g = gray.float()
    # the 4-neighbour Laplacian on the interior, by slicing (a 3 x 3 conv2d took 7 ms at 640 x 360 on 2 cores)
    lap = g[1:-1, :-2] + g[1:-1, 2:] + g[:-2, 1:-1] + g[2:, 1:-1] - 4.0 * g[1:-1, 1:-1]
    sharp = 1.0 - float(torch.exp(-lap.var() / params.sharp_scale))
    bad = float(((gray < 10 / 255) | (gray > 245 / 255)).float().mean())
    return max(0.0, min(1.0, sharp * (1.0 - 2.0 * bad)))


def frame_weights(rgb: np.ndarray, depth: np.ndarray, static_depth: np.ndarray, points: np.ndarray, normals: np.ndarray,
                  eye: np.ndarray, rows: np.ndarray, cols: np.ndarray, params: WeightParams = WeightParams()) -> torch.Tensor:
    """The fusion weights of a frame's observations of surface points.

    Args:
        rgb: (H, W, 3) uint8 frame. depth: (H, W) observed metres (0 invalid). static_depth: (H, W) D_M.
        points, normals: (M, 3) the observed surface points and their unit normals (world). eye: (3,) camera centre.
        rows, cols: (M,) the pixel of each observation.

    Returns:
        (M,) float32 weights (the frame's quality q, computed from its own pixels, included).
    """
    view = (eye - points).astype(np.float32)
    dist = np.sqrt(np.einsum("ij,ij->i", view, view))
    cos_inc = np.abs(np.einsum("ij,ij->i", normals, view)) / np.maximum(dist, 1e-9)
    d = np.where(depth > 0, depth, static_depth).astype(np.float32)
    px = rows * d.shape[1] + cols
    gx, gy = (cv2.Sobel(d, cv2.CV_32F, 1, 0, ksize=3).reshape(-1)[px], cv2.Sobel(d, cv2.CV_32F, 0, 1, ksize=3).reshape(-1)[px])
    grad = np.hypot(gx, gy) / 8.0
    q = image_quality(torch.from_numpy(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)).float() / 255.0, params)
    return fusion_weights(torch.from_numpy(cos_inc).float(), torch.from_numpy(dist).float(), torch.from_numpy(grad).float(),
                          q, params)


def colour_pixels(depth: np.ndarray, static_depth: np.ndarray, mask: np.ndarray, params: FusionParams = FusionParams(),
                  guard_px: int = 5) -> np.ndarray:
    """(H, W) bool: the pixels whose colour may be fused.

    A pixel gives colour when it is off the vehicle mask and its guard band (``guard_px`` at 1280 wide, scaled), on the
    model, and its depth agrees with the model's. A depth hole (0) gives colour only where the mean depth of its
    observed neighbours agrees: dark car bodies are mostly holes, and their colour must not reach the wall behind them;
    a hole with no observed neighbour gives none.

    Args:
        depth: (H, W) float32 observed metres, 0 invalid. static_depth: (H, W) D_M, 0 off the model.
        mask: (H, W) bool vehicle pixels.
    """
    H, W = depth.shape
    scale = W / 1280.0
    r = max(1, int(round(guard_px * scale)))
    guard = cv2.dilate(mask.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2)).astype(bool)
    valid = depth > 0
    win = (max(3, int(round(params.hole_window_px * scale))) | 1,) * 2
    num = cv2.boxFilter(depth, -1, win, normalize=False, borderType=cv2.BORDER_CONSTANT)
    den = cv2.boxFilter(valid.astype(np.float32), -1, win, normalize=False, borderType=cv2.BORDER_CONSTANT)
    d = np.where(valid, depth, num / np.maximum(den, 1.0))
    return (static_depth > 0) & ~guard & (valid | (den > 0.5)) & (np.abs(d - static_depth) < params.agree_m)

"""M_tex accumulators: every sample's fusion state is a vector of sums, so frames commute and stores merge by adding.

Channels (``CHANNELS``), per surface sample, for weights ``w`` of one observation:

- ``w``, ``w_L``, ``w_a``, ``w_b``: LAB with plain weights (the paper's Cfg B)
- ``wg``, ``wg_L``: luminance with power-flattened weights ``w**gamma`` (gamma 0.5; the full system, Cfg C)
- ``w_R``, ``w_G``, ``w_B``: the sRGB baseline (Cfg A)
- ``n``: observation count
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .color import lab_to_srgb, srgb_to_lab

__all__ = ["CHANNELS", "C", "FusionParams", "observation_sums", "accumulate", "resolve"]

CHANNELS = ("w", "w_L", "w_a", "w_b", "wg", "wg_L", "w_R", "w_G", "w_B", "n")
C = len(CHANNELS)
_I = {name: k for k, name in enumerate(CHANNELS)}


@dataclass(frozen=True)
class FusionParams:
    """Fusion parameters (the paper's values)."""

    gamma_L: float = 0.5  # luminance weights are w ** gamma_L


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
    acc.index_add_(1, index, sums.T.to(acc.dtype))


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

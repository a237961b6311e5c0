"""Image and mask metrics of the benchmark. LPIPS is not computed: its network weights would have to be downloaded,
which this project does not do at run time; the reports say so."""

from __future__ import annotations

import numpy as np
import torch
from kornia.metrics import ssim as _ssim

__all__ = ["psnr", "ssim_map", "mask_scores", "vehicle_residue"]


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB of two arrays of colours in 0..255 (any shape, same shape)."""
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float(10 * np.log10(255.0 ** 2 / max(mse, 1e-12)))


def ssim_map(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(H, W) SSIM of two (H, W, 3) uint8 images: Gaussian window 11, sigma 1.5 (Wang et al. 2004), channel mean."""
    ta = torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1)[None].float() / 255
    tb = torch.from_numpy(np.ascontiguousarray(b)).permute(2, 0, 1)[None].float() / 255
    return _ssim(ta, tb, 11)[0].mean(0).numpy()


def mask_scores(tp: int, fp: int, fn: int) -> dict[str, float]:
    """IoU, precision and recall from pooled pixel counts."""
    return {"iou": tp / max(tp + fp + fn, 1), "precision": tp / max(tp + fp, 1), "recall": tp / max(tp + fn, 1)}


def vehicle_residue(twin: np.ndarray, gt: np.ndarray, occluded: np.ndarray, threshold: float = 30.0) -> tuple[int, int]:
    """Occluded-floor pixels where the twin still shows a vehicle: (residue pixels, occluded pixels compared).

    A pixel counts as residue when its mean absolute colour difference to every GT pixel of its 3 x 3 neighbourhood
    (after exposure alignment) exceeds ``threshold`` (0..255): the floor under a parked car should show the floor,
    not the car. The neighbourhood keeps a thin parking line half a pixel off, which is resampling, not residue.

    Args:
        twin, gt: (H, W, 3) uint8 images. occluded: (H, W) bool, the pixels on the floor under where cars stood.
    """
    t, g = twin.astype(np.float32), np.pad(gt.astype(np.float32), ((1, 1), (1, 1), (0, 0)), mode="edge")
    H, W = occluded.shape
    diff = np.min([np.abs(t - g[dy:dy + H, dx:dx + W]).mean(-1) for dy in range(3) for dx in range(3)], axis=0)
    return int((diff[occluded] > threshold).sum()), int(occluded.sum())

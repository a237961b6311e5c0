"""Image and mask metrics of the benchmark. LPIPS is not computed: its network weights would have to be downloaded,
which this project does not do at run time; the reports say so."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["psnr", "ssim_map", "mask_scores", "vehicle_residue"]


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB of two arrays of colours in 0..255 (any shape, same shape)."""
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float(10 * np.log10(255.0 ** 2 / max(mse, 1e-12)))


def ssim_map(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(H, W) SSIM of two (H, W, 3) uint8 images: Gaussian window 11, sigma 1.5 (Wang et al. 2004), reflected
    borders, channel mean; kornia's ``metrics.ssim`` map, by separable filters (1 s -> 0.05 s at 1280 x 720)."""
    x, y = (np.ascontiguousarray(v, np.float32) * np.float32(1 / 255) for v in (a, b))
    blur = lambda v: cv2.GaussianBlur(v, (11, 11), 1.5, borderType=cv2.BORDER_REFLECT_101)  # noqa: E731
    mx, my = blur(x), blur(y)
    sxx, syy, sxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    s = (2 * mx * my + c1) * (2 * sxy + c2) / ((mx * mx + my * my + c1) * (sxx + syy + c2) + 1e-12)
    return s.mean(2)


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
    H, W = occluded.shape
    r, c = np.nonzero(occluded)  # only there (a few per cent of the frame)
    t = twin[r, c].astype(np.float32)
    diff = np.min([np.abs(t - gt[np.clip(r + dy, 0, H - 1), np.clip(c + dx, 0, W - 1)].astype(np.float32)).mean(-1)
                   for dy in (-1, 0, 1) for dx in (-1, 0, 1)], axis=0) if len(r) else np.zeros(0)
    return int((diff > threshold).sum()), int(len(r))

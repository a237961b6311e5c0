"""Image and mask metrics of the benchmark.

LPIPS is not computed, and the reports say so: no package on the registry ships its whole network. ``lpips`` 0.1.4
ships only the linear heads (``weights/v0.1/alex.pth``, 6 kB) and builds its AlexNet/VGG trunk with torchvision's
``pretrained=True``, a download at run time; ``lpips-nnx`` ships the same heads, ``jaxlpips`` and ``lpips-j`` fetch
their weights from a hub. ``stlpips-pytorch`` 0.0.2 does ship a whole network (61 MB), but it is ST-LPIPS, a
shift-tolerant trunk trained anew (Ghildyal and Liu, 2022): a different metric from the paper's, whose values do not
compare with its 0.13, and it needs torchvision, which this CPU install does not carry."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["psnr", "PsnrSum", "ssim_map", "mask_scores", "vehicle_residue"]


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB of two arrays of colours in 0..255 (any shape, same shape)."""
    return _decibels(float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)))


def _decibels(mse: float) -> float:
    """PSNR in dB of a mean squared error of colours in 0..255 (floored at 1e-12: identical colours are finite)."""
    return float(10 * np.log10(255.0 ** 2 / max(mse, 1e-12)))


class PsnrSum:
    """The PSNR of many images' colours together (as :func:`psnr` of them all concatenated) without keeping them:
    the sum of squared differences, exact in integers, and the count. 143 held-out views at 1280 x 720 kept whole
    and converted to float64 took 11.7 GB."""

    def __init__(self) -> None:
        self.sse, self.n = 0, 0

    def add(self, a: np.ndarray, b: np.ndarray) -> None:
        """a, b: colours in 0..255, uint8, any shape, the same shape."""
        if a.shape != b.shape:
            raise ValueError(f"colours of shapes {a.shape} and {b.shape}")
        d = a.astype(np.int32) - b.astype(np.int32)
        self.sse += int(np.einsum("i,i->", d.reshape(-1), d.reshape(-1), dtype=np.int64))
        self.n += d.size

    def psnr(self) -> float:
        """dB; 0 with nothing added (as black against white)."""
        return _decibels(self.sse / self.n if self.n else 255.0 ** 2)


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

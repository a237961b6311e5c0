"""Pixel binning: a wide RGB-D frame brought to the fusion's working width (``[fusion] max_width_px``) by an integer
factor, so that a 1280 x 720 stream costs what a 640 x 360 one does.

Binning b x b averages the colour of each block (a box filter: no aliasing) and its observed depths (holes left out),
seen by the camera of the block centres. Against fusing every pixel it trades texture detail for speed: on the demo
at 1280 x 720, SSIM drops by 0.04 while PSNR stays, and the vehicle residue falls (``benchmarks/RESULTS.md``).
Taking every b-th pixel instead scored lower on all three.
"""

from __future__ import annotations

import cv2
import numpy as np

from .camera import Intrinsics

__all__ = ["bin_factor", "bin_frame", "bin_mask", "unbin_mask"]


def bin_factor(width: int, max_width_px: int) -> int:
    """The smallest integer b with ``width / b <= max_width_px`` (1 when ``max_width_px`` is 0: never bin)."""
    return max(1, -(-width // max_width_px)) if max_width_px > 0 else 1


def bin_frame(rgb: np.ndarray, depth: np.ndarray, K: Intrinsics, b: int) -> tuple[np.ndarray, np.ndarray, Intrinsics]:
    """Bin a frame b x b (rows and columns past the last whole block are dropped).

    Args:
        rgb: (H, W, 3) uint8. depth: (H, W) float32 metres, 0 invalid. K: the frame's camera.

    Returns:
        rgb (H // b, W // b, 3) uint8, the block means; depth (H // b, W // b) float32, the mean of each block's
        observed depths (0 where it has none); the camera whose pixel centres are the block centres.
    """
    H, W = depth.shape
    h, w = H // b, W // b
    size = (w, h)
    colour = cv2.resize(rgb[:h * b, :w * b], size, interpolation=cv2.INTER_AREA)
    d = depth[:h * b, :w * b]
    num = cv2.resize(d, size, interpolation=cv2.INTER_AREA)
    den = cv2.resize((d > 0).astype(np.float32), size, interpolation=cv2.INTER_AREA)
    binned = np.where(den > 0, num / np.maximum(den, 1e-6), np.float32(0)).astype(np.float32)
    # block (i, j) is centred on pixel (b i + (b - 1) / 2, b j + (b - 1) / 2) of the frame
    c = (b - 1) / 2
    return colour, binned, Intrinsics(K.fx / b, K.fy / b, (K.cx - c) / b, (K.cy - c) / b, w, h)


def bin_mask(mask: np.ndarray, b: int) -> np.ndarray:
    """(H // b, W // b) bool: the blocks holding any pixel of ``mask`` (H, W)."""
    h, w = mask.shape[0] // b, mask.shape[1] // b
    return mask[:h * b, :w * b].reshape(h, b, w, b).any(axis=(1, 3))


def unbin_mask(mask: np.ndarray, b: int, shape: tuple[int, int]) -> np.ndarray:
    """A binned (h, w) bool mask back at the frame's (H, W): each block's pixels take its value, leftovers False."""
    out = np.zeros(shape, bool)
    up = np.repeat(np.repeat(mask, b, 0), b, 1)
    out[:up.shape[0], :up.shape[1]] = up
    return out

"""Metrics of the benchmark (PSNR, SSIM, masks, completeness, vehicle residue) and the paper's tables."""

from .metrics import mask_scores, psnr, ssim_map, vehicle_residue

__all__ = ["psnr", "ssim_map", "mask_scores", "vehicle_residue"]

"""Synthetic parking lots and sensor sequences with ground truth: the benchmark every quality figure is measured on."""

from .generate import generate
from .presets import PRESETS, SimPreset

__all__ = ["generate", "PRESETS", "SimPreset"]

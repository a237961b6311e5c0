"""Synthetic parking lots and sensor sequences with ground truth: the benchmark every quality figure is measured on."""

from .generate import SimOptions, generate
from .presets import PRESETS, SimPreset

__all__ = ["SimOptions", "generate", "PRESETS", "SimPreset"]

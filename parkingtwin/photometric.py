"""Photometric calibration of a sequence's camera: per-frame exposure and vignetting, undone at the reader.

Auto-exposure changes a frame's brightness by whole stops, and no per-texel weighting can tell that from the lot's
own lighting; the camera knows it (RealSense and ZED report exposure and gain per frame, and photometric SLAM datasets
carry them with a vignette image). Where a sequence has them, frames are brought to its reference exposure before
fusion, so that the twin keeps the lot's lighting and loses the camera's.

Files, both optional, beside ``pose/``:

- ``exposure.txt``: lines ``<frame name> <ev>``, the frame's exposure in stops relative to the reference
  (linear intensity = radiance x 2^ev); ``#`` starts a comment.
- ``vignette.png``: 16-bit, the frame's size: the relative attenuation of each pixel (65535 = none).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError
from .selfcal import decode_u8

__all__ = ["Photometric", "read_photometric", "write_photometric"]

_LEVELS = 256  # steps of the vignette's gain per frame table
_DECODE = decode_u8(np.arange(256, dtype=np.uint8))  # sRGB -> linear
_N = 4096
_Y = (np.arange(_N) + 0.5) / _N
_ENCODE = np.clip(
    np.round(255 * np.where(_Y <= 0.0031308, 12.92 * _Y, 1.055 * _Y ** (1 / 2.4) - 0.055)), 0, 255
).astype(np.uint8)


def _table(ev: np.ndarray) -> np.ndarray:
    """(len(ev), 256) uint8: each byte of sRGB brought to linear, scaled by 2^ev, and back."""
    lin = _DECODE[None, :].astype(np.float64) * np.exp2(ev)[:, None]
    return _ENCODE[np.minimum(lin * _N, _N - 1).astype(np.int64)]


@dataclass(frozen=True)
class Photometric:
    """``exposure``: frame name -> EV relative to the reference (empty: unknown); ``vignette``: (H, W) float32 in
    (0, 1] or None."""

    exposure: dict[str, float]
    vignette: np.ndarray | None = None
    _level: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)
    _gains: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.vignette is not None:
            # the inverse vignette in _LEVELS steps of log gain (0.25 % apart over the lens' range: well under half a
            # code value), so that a frame is corrected by one table per frame: (level, byte) -> byte
            inv = np.log2(1.0 / self.vignette.astype(np.float64))
            lo, hi = float(inv.min()), float(inv.max())
            step = max((hi - lo) / (_LEVELS - 1), 1e-9)
            level = np.rint((inv - lo) / step).astype(np.int32)
            object.__setattr__(self, "_level", np.repeat(level[..., None] * 256, 3, axis=2))
            object.__setattr__(self, "_gains", lo + step * np.arange(_LEVELS))

    def binned(self, b: int) -> "Photometric":
        """The calibration of the frames binned b x b (:func:`parkingtwin.binning.bin_frame`): the vignette's block
        means. Correcting a binned frame costs a quarter at b = 2, and differs from binning a corrected one only where
        a block holds an edge (the vignette is flat within a block)."""
        if b <= 1 or self.vignette is None:
            return self
        H, W = self.vignette.shape
        v = cv2.resize(self.vignette[: H // b * b, : W // b * b], (W // b, H // b), interpolation=cv2.INTER_AREA)
        return Photometric(self.exposure, v)

    def correct(self, rgb: np.ndarray, name: str) -> np.ndarray:
        """(H, W, 3) uint8 sRGB of frame ``name`` -> the same at the reference exposure, without vignetting."""
        ev = -self.exposure.get(name, 0.0)
        if self._level is None:
            if ev == 0:
                return rgb
            return cv2.LUT(np.ascontiguousarray(rgb), _table(np.array([ev]))[0])
        table = _table(self._gains + ev).reshape(-1)  # (levels * 256,) bytes
        return np.take(table, self._level + rgb)


def read_photometric(root: str | Path, names: list[str], shape: tuple[int, int]) -> Photometric | None:
    """The calibration in dataset ``root`` (None when it has neither file); ``shape`` is the frames' (H, W)."""
    root = Path(root)
    ep, vp = root / "exposure.txt", root / "vignette.png"
    if not ep.exists() and not vp.exists():
        return None
    exposure: dict[str, float] = {}
    if ep.exists():
        known = set(names)
        for k, line in enumerate(ep.read_text().splitlines(), 1):
            line = line.split("#", 1)[0].split()
            if not line:
                continue
            try:
                name, ev = line[0], float(line[1])
                if len(line) != 2 or not np.isfinite(ev) or abs(ev) > 20:
                    raise ValueError
            except (ValueError, IndexError):
                raise InputError(f"{ep}:{k}", "expected '<frame name> <ev>' with a finite EV within +-20") from None
            if name not in known:
                raise InputError(f"{ep}:{k}", f"frame {name!r} has no pose")
            exposure[name] = ev
    vignette = None
    if vp.exists():
        v = cv2.imread(str(vp), cv2.IMREAD_UNCHANGED)
        if v is None or v.dtype != np.uint16 or v.shape != tuple(shape):
            raise InputError(vp, f"not a 16-bit single-channel image of the frames' size {shape[::-1]}")
        if v.min() < 655:
            raise InputError(vp, "attenuation below 1 % (a zero would blow the pixel up)")
        vignette = v.astype(np.float32) / 65535.0
    return Photometric(exposure, vignette)


def write_photometric(root: str | Path, exposure: dict[str, float], vignette: np.ndarray | None = None) -> None:
    """Write ``exposure.txt`` (and ``vignette.png`` from (H, W) float attenuation in (0, 1]) into dataset ``root``."""
    root = Path(root)
    lines = ["# frame exposure in EV relative to the reference (parkingtwin/photometric.py)"]
    lines += [f"{name} {ev:+.4f}" for name, ev in exposure.items()]
    (root / "exposure.txt").write_text("\n".join(lines) + "\n")
    if vignette is not None:
        cv2.imwrite(str(root / "vignette.png"), np.round(np.clip(vignette, 0.01, 1) * 65535).astype(np.uint16))

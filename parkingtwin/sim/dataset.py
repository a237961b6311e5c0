"""Writing a simulated sequence in the ICPARK dataset layout, with its ground truth and a contact sheet."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import fpng
import numpy as np

from ..camera import Intrinsics

__all__ = ["DatasetWriter", "contact_sheet", "depth_colour", "write_png", "write_rgb_png"]


def depth_colour(depth_mm: np.ndarray, max_m: float = 20.0) -> np.ndarray:
    """(H, W) uint16 mm -> (H, W, 3) uint8 RGB, invalid black."""
    d = np.clip(depth_mm.astype(np.float32) / 1000.0 / max_m, 0, 1)
    c = cv2.applyColorMap((255 * (1 - d)).astype(np.uint8), cv2.COLORMAP_TURBO)[:, :, ::-1]
    c[depth_mm == 0] = 0
    return c


def _pose_text(T: np.ndarray) -> str:
    return "\n".join(" ".join(f"{v:.9f}" for v in row) for row in T) + "\n"


# Sensor frames (colour, depth) carry noise in their low bits, which zlib hardly compresses (1280 x 720 colour: 1.9
# against 2.8 MB) at 20-30x the time: they are stored PNGs, 5 ms to write and 3 ms to read, where zlib level 1 takes
# 70-120 ms and 15-34 ms (benchmarks/RESULTS.md). Noise-free GT images compress well and are written by fpng (5 ms).
_PNG_STORED = [cv2.IMWRITE_PNG_COMPRESSION, 0, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
_PNG_MASK = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]  # 1.5 ms, 4 kB


def write_png(path: Path, image: np.ndarray, stored: bool = True) -> None:
    """An (H, W) uint8/uint16 or (H, W, 3) uint8 RGB image as PNG: stored (no compression) or compressed for masks."""
    bgr = image[:, :, ::-1] if image.ndim == 3 else image
    if not cv2.imwrite(str(path), bgr, _PNG_STORED if stored else _PNG_MASK):
        raise OSError(f"{path}: cannot write the image")


def write_rgb_png(path: Path, rgb: np.ndarray) -> None:
    """A noise-free (H, W, 3) uint8 RGB image as a compressed PNG by fpng (5 ms at 1280 x 720; zlib: 30-40 ms)."""
    path.write_bytes(fpng.from_ndarray(np.ascontiguousarray(rgb)))


class DatasetWriter:
    """Writes ``pose/NNNN.txt`` (T_first_from_current), ``first_pose_osm.txt`` (T_world_from_first), ``color/``,
    ``depth/`` (uint16 mm, 0 invalid), ``K_rectified.npz`` (K, W, H) and ``gt/`` (mask, static, scene.json); the
    camera's ``exposure.txt`` and ``vignette.png`` are written by ``parkingtwin.photometric``. :meth:`create` makes
    the layout; any number of writers (one per rendering process) then write frames into it."""

    def __init__(self, out: str | Path, T_w_first: np.ndarray) -> None:
        self.out = Path(out)
        self.T_first_w = np.linalg.inv(T_w_first)

    @classmethod
    def create(cls, out: str | Path, K: Intrinsics, T_w_first: np.ndarray) -> "DatasetWriter":
        out = Path(out)
        for sub in (
            "pose",
            "color",
            "depth",
            "gt/mask",
            "gt/vehicle",
            "gt/static",
            "gt/pose",
            "eval/pose",
            "eval/static",
            "eval/depth",
        ):
            (out / sub).mkdir(parents=True, exist_ok=True)
        (out / "first_pose_osm.txt").write_text(_pose_text(T_w_first))
        with open(out / "K_rectified.npz", "wb") as f:
            np.savez(f, K=K.K, W=np.int64(K.width), H=np.int64(K.height))
        return cls(out, T_w_first)

    def frame(self, i: int, T_wc_written: np.ndarray, T_wc_true: np.ndarray, r: dict) -> None:
        name = f"{i:04d}"
        (self.out / "pose" / f"{name}.txt").write_text(_pose_text(self.T_first_w @ T_wc_written))
        (self.out / "gt" / "pose" / f"{name}.txt").write_text(_pose_text(self.T_first_w @ T_wc_true))
        write_png(self.out / "color" / f"{name}.png", r["rgb"])
        write_png(self.out / "depth" / f"{name}.png", r["depth_mm"])
        write_png(self.out / "gt" / "mask" / f"{name}.png", r["mask"].astype(np.uint8) * 255, stored=False)
        write_png(self.out / "gt" / "vehicle" / f"{name}.png", r["vehicle"], stored=False)
        write_rgb_png(self.out / "gt" / "static" / f"{name}.png", r["static_rgb"])

    def eval_view(self, k: int, T_wc: np.ndarray, static_rgb: np.ndarray, depth_m: np.ndarray) -> None:
        name = f"{k:04d}"
        (self.out / "eval" / "pose" / f"{name}.txt").write_text(_pose_text(self.T_first_w @ T_wc))
        write_rgb_png(self.out / "eval" / "static" / f"{name}.png", static_rgb)
        write_png(self.out / "eval" / "depth" / f"{name}.png", np.round(depth_m * 1000).astype(np.uint16), stored=False)

    def scene_json(self, scene: dict) -> None:
        (self.out / "gt" / "scene.json").write_text(json.dumps(scene, indent=1, sort_keys=True))


def contact_sheet(samples: list[tuple[int, dict]], path: str | Path, width: int = 320) -> Path:
    """One row per sampled frame: colour, sensor depth, vehicle mask over colour, the static GT view."""
    rows = []
    for i, r in samples:
        h = int(round(r["rgb"].shape[0] * width / r["rgb"].shape[1]))
        overlay = r["rgb"].copy()
        overlay[r["mask"]] = (0.45 * overlay[r["mask"]] + 0.55 * np.array([230, 40, 40])).astype(np.uint8)
        tiles = [cv2.resize(im, (width, h), interpolation=cv2.INTER_AREA)
                 for im in (r["rgb"], depth_colour(r["depth_mm"]), overlay, r["static_rgb"])]
        labels = [
            f"#{i} EV {r['ev']:+.1f}{' blur' if r['blurred'] else ''}",
            "depth 0-20 m",
            f"vehicles {r['mask'].mean():.0%}",
            "GT static",
        ]
        for t, text in zip(tiles, labels, strict=False):
            cv2.rectangle(t, (0, 0), (width, 18), (0, 0, 0), -1)
            cv2.putText(t, text, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(np.concatenate([np.pad(t, ((2, 2), (2, 2), (0, 0)), constant_values=255) for t in tiles], 1))
    sheet = np.concatenate(rows, 0)
    path = Path(path)
    cv2.imwrite(str(path), sheet[:, :, ::-1])
    return path

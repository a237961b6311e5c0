"""The twin as a user sees it: the exported GLB itself rendered at the held-out views and scored on the whole frame.

No gain, nothing masked: every pixel of the view counts, a pixel the GLB does not cover is black. Figures:
``psnr_glb`` and ``ssim_glb`` (whole frame), ``psnr_glb_in_range`` (pixels whose GT depth is within 20 m), and each
after one gain per linear channel for the whole twin (``..._gain``). The same
scoring applies to any renderer with ``render(K, T_wc) -> (image, hit, depth)``, e.g. the depth-fusion baseline's
:class:`~parkingtwin.tiles.evaluate.MeshRenderer`, so both are measured the same way.
"""

from __future__ import annotations

import io
from pathlib import Path

import cv2
import numpy as np
import trimesh

from parkingtwin.camera import Intrinsics, pixel_rays
from parkingtwin.datasets import IcparkDataset
from parkingtwin.eval.metrics import PsnrSum, ssim_map
from parkingtwin.selfcal import decode_u8, srgb_encode

from .evaluate import held_out_view

__all__ = ["GlbRenderer", "score_as_seen"]

IN_RANGE_M = 20.0


class GlbRenderer:
    """Ray casting of a GLB (y-up, as exported) in the world frame (z-up): base-colour textures sampled at the
    interpolated UVs (nearest texel), vertex colours interpolated, anything else grey."""

    def __init__(self, glb: bytes) -> None:
        import open3d as o3d

        self.o3d = o3d
        scene = trimesh.load(io.BytesIO(glb), file_type="glb", force="scene", process=False)
        verts, faces, uvs, cols, images, image_of = [], [], [], [], [], []
        n = 0
        for m in scene.dump():
            v = np.asarray(m.vertices, np.float64)
            verts.append(np.column_stack([v[:, 0], -v[:, 2], v[:, 1]]))  # glTF y-up back to world z-up
            faces.append(np.asarray(m.faces, np.int64) + n)
            n += len(v)
            image = getattr(getattr(m.visual, "material", None), "baseColorTexture", None)
            uv = getattr(m.visual, "uv", None)
            if image is not None and uv is not None and len(uv) == len(v):
                images.append(np.asarray(image.convert("RGB")))
                uvs.append(np.asarray(uv, np.float64))
                cols.append(np.zeros((len(v), 3)))
                image_of.append(np.full(len(m.faces), len(images) - 1))
            else:
                c = getattr(m.visual, "vertex_colors", None)
                cols.append(np.asarray(c, np.float64)[:, :3] if c is not None and len(c) == len(v)
                            else np.full((len(v), 3), 128.0))
                uvs.append(np.zeros((len(v), 2)))
                image_of.append(np.full(len(m.faces), -1))
        self.faces = np.concatenate(faces)
        self.uv, self.colours, self.images = np.concatenate(uvs), np.concatenate(cols), images
        self.image_of = np.concatenate(image_of)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.concatenate(verts).astype(np.float32)),
                                 o3d.core.Tensor(self.faces.astype(np.uint32)))

    def render(self, K: Intrinsics, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(H, W, 3) uint8 image, (H, W) hit, (H, W) float32 z-depth metres (0 where nothing is hit)."""
        o, d = pixel_rays(K, T_wc)
        hit = self.scene.cast_rays(self.o3d.core.Tensor(np.concatenate([o, d], 1).astype(np.float32)))
        t = hit["t_hit"].numpy()
        ok = np.isfinite(t)
        prim = hit["primitive_ids"].numpy().astype(np.int64)[ok]
        bary = hit["primitive_uvs"].numpy()[ok].astype(np.float64)
        w = np.column_stack([1 - bary.sum(1), bary[:, 0], bary[:, 1]])  # (M, 3) weights of the face's corners
        f = self.faces[prim]
        colour = np.einsum("mk,mkc->mc", w, self.colours[f])
        uv = np.einsum("mk,mkc->mc", w, self.uv[f])
        which = self.image_of[prim]
        for k, image in enumerate(self.images):  # one gather per texture
            sel = np.flatnonzero(which == k)
            h, wd = image.shape[:2]
            px = np.clip((uv[sel, 0] % 1.0 * wd).astype(np.int64), 0, wd - 1)
            py = np.clip(((1.0 - uv[sel, 1] % 1.0) * h).astype(np.int64), 0, h - 1)
            colour[sel] = image[py, px]
        img = np.zeros((len(t), 3), np.uint8)
        img[ok] = np.clip(colour + 0.5, 0, 255).astype(np.uint8)
        depth = np.where(ok, t, 0).astype(np.float32)  # pixel_rays are scaled so that t is z-depth
        return img.reshape(K.height, K.width, 3), ok.reshape(K.height, K.width), depth.reshape(K.height, K.width)


def score_as_seen(dataset: str | Path, renderer, out_dir: str | Path | None = None, name: str = "glb") -> dict:
    """Whole-frame figures of ``renderer`` at the dataset's held-out views (module docstring); with ``out_dir``,
    the first 8 views as pictures (GT | render | 4 x |difference|) ``<name>_<view>.png``.

    Beside them, ``..._gain``: the same after one gain per colour channel for the whole twin (least squares over
    every view's covered pixels within 20 m, on linear colours: an exposure), the one brightness no system can know
    without the camera's calibration: a twin fused from raw frames holds the lot at its own reference (its first
    frame normally exposed, :mod:`parkingtwin.selfcal`)."""
    dataset = Path(dataset)
    ds = IcparkDataset(dataset)
    whole, in_range, ssims, covered = PsnrSum(), PsnrSum(), [], 0
    ab, aa, views = np.zeros(3), np.zeros(3), []
    poses = sorted((dataset / "eval" / "pose").glob("*.txt"))
    for k, p in enumerate(poses):
        T, gt, gd = held_out_view(dataset, ds, p)
        img, hit, _ = renderer.render(ds.K, T)
        near = (gd > 0) & (gd < IN_RANGE_M)
        whole.add(img, gt)
        in_range.add(img[near], gt[near])
        ssims.append(float(ssim_map(img, gt).mean()))
        covered += int(hit.sum())
        a, b = decode_u8(img[near & hit]).astype(np.float64), decode_u8(gt[near & hit]).astype(np.float64)
        ab, aa = ab + (a * b).sum(0), aa + (a * a).sum(0)
        views.append((p, cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1])[1]))  # lossless, a third
        if out_dir is not None and k < 8:
            Path(out_dir).mkdir(parents=True, exist_ok=True)
            diff = np.clip(4 * np.abs(img.astype(np.int16) - gt.astype(np.int16)), 0, 255).astype(np.uint8)
            cv2.imwrite(str(Path(out_dir) / f"{name}_{p.stem}.png"), np.concatenate([gt, img, diff], 1)[:, :, ::-1])
    gain = ab / np.maximum(aa, 1e-9)
    return {f"psnr_{name}": round(whole.psnr(), 3), f"psnr_{name}_in_range": round(in_range.psnr(), 3),
            f"ssim_{name}": round(float(np.mean(ssims)), 4),
            f"covered_{name}": round(covered / max(whole.n // 3, 1), 4),
            **_with_gain(dataset, ds, views, gain, name)}


def _with_gain(dataset: Path, ds: IcparkDataset, views: list, gain: np.ndarray, name: str) -> dict:
    """The whole-frame figures of the views (held-out pose file, the render as PNG bytes) after one gain (3,) per
    linear channel; the GT read again (holding every view's GT and render cost a region's eval 1.1 GB)."""
    whole, in_range, ssims = PsnrSum(), PsnrSum(), []
    for p, png in views:
        _, gt, gd = held_out_view(dataset, ds, p)
        near = (gd > 0) & (gd < IN_RANGE_M)
        img = cv2.imdecode(png, cv2.IMREAD_UNCHANGED)
        lit = np.rint(srgb_encode(decode_u8(img) * gain.astype(np.float32)) * 255).astype(np.uint8)
        whole.add(lit, gt)
        in_range.add(lit[near], gt[near])
        ssims.append(float(ssim_map(lit, gt).mean()))
    return {f"psnr_{name}_gain": round(whole.psnr(), 3), f"psnr_{name}_in_range_gain": round(in_range.psnr(), 3),
            f"ssim_{name}_gain": round(float(np.mean(ssims)), 4), f"{name}_gain": [round(float(g), 4) for g in gain]}

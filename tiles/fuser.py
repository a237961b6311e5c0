"""One RGB-D frame into the tile store (M_dyn + M_tex): texel addressing and the per-frame fusion chain.

Fusion is pixel-driven: each pixel's ray meets the static model (D_M) at one surface sample, so a frame's cost is
bounded by its pixels, not by the lot. Pixels on vehicles (the mask and a guard band round it), off the model, or whose
depth disagrees with the model (something the mask missed; for a depth hole, its neighbours' mean depth) give no colour.

The chain is whole-array work on the frame's pixels: the pixels that give colour are ordered once, every tile's floor
observations and then every tile's wall observations, so each is one contiguous run of the same arrays; points,
weights, colours and texel indices are computed on those arrays with per-face lookup tables (no loop over pixels; one
over the few tiles a frame sees, for their accumulators). Frames wider than ``[fusion] max_width_px`` are binned first
(:mod:`parkingtwin.binning`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from ..binning import bin_factor, bin_frame, bin_mask
from ..camera import Intrinsics, camera_rays
from ..dynamic import DynamicParams, frame_mask
from ..fusion import (FusionParams, WeightParams, channel_sums, colour_pixels, depth_gradient, lab_from_srgb,
                      fusion_weights, image_quality)
from ..geometry import Surface
from ..geometry.raycast import StaticRaycaster
from .cache import TileCache
from .store import TileStore

__all__ = ["SampleIndex", "FrameFuser"]


class SampleIndex:
    """Which surface sample a point on the static model is: the texel addressing shared by fusion and rendering.

    Every face carries what its texel index needs (its tile's origin for floor faces; its wall segment's start,
    direction, length and first column for wall faces), so a whole frame is addressed in one pass.
    """

    def __init__(self, store: TileStore, rc: StaticRaycaster | None = None) -> None:
        self.store = store
        self.rc = rc or StaticRaycaster({t: store.mesh(t) for t in store.tiles})
        S = store.grid.size_m
        g = store.attrs["params"]["geometry"]
        self.n, self.texel, self.H = store.floor_n, g["floor_texel_m"], g["storey_height_m"]
        rc, F = self.rc, len(self.rc.face_tile)
        origin = np.array([[k[0] * S, k[1] * S] for k in rc.keys], np.float64).reshape(-1, 2)
        self.is_floor = rc.face_surface == Surface.FLOOR
        self.is_wall = (rc.face_surface == Surface.WALL) & (rc.face_segment >= 0)
        self.face_origin = origin[rc.face_tile].astype(np.float32)  # (F, 2); float32 as the points are
        # wall faces: segment start a (F, 2), unit direction e (F, 2), columns per metre, columns, first flat column
        self.wall_a, self.wall_e = np.zeros((F, 2)), np.zeros((F, 2))
        self.wall_cpm, self.wall_cols, self.wall_start = np.zeros(F), np.ones(F, np.int64), np.zeros(F, np.int64)
        self.rows = 1
        for k, key in enumerate(rc.keys):
            s = store.samples(key)
            self.rows = s.wall_rows
            sel = np.flatnonzero(self.is_wall & (rc.face_tile == k))
            if not len(sel):
                continue
            seg = rc.face_segment[sel]
            a, b = s.walls[seg, 0], s.walls[seg, 1]
            L = np.maximum(np.linalg.norm(b - a, axis=1), 1e-9)
            cols = s.wall_columns[seg]
            self.wall_a[sel], self.wall_e[sel] = a, (b - a) / L[:, None]
            self.wall_cpm[sel], self.wall_cols[sel] = cols / L, cols
            self.wall_start[sel] = (np.cumsum(s.wall_columns) - s.wall_columns)[seg]

    def __call__(self, P: np.ndarray, face: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points (M, 3) on faces (M,) -> tile index into ``rc.keys`` (M,), flat sample index (M,), is_floor (M,).

        Faces that carry no samples (tops, outer faces) get index 0 and is_floor False; callers keep floor and wall
        faces only.
        """
        face = np.asarray(face, np.intp)
        is_floor, is_wall = self.is_floor[face], self.is_wall[face]
        flat = np.zeros(len(face), np.int64)
        fl, wl = np.flatnonzero(is_floor), np.flatnonzero(is_wall)
        flat[fl] = self.floor_flat(P[fl, 0], P[fl, 1], face[fl])
        flat[wl] = self.wall_flat(P[wl, 0], P[wl, 1], P[wl, 2], face[wl])
        return self.rc.face_tile[face], flat, is_floor

    def floor_flat(self, x: np.ndarray, y: np.ndarray, face: np.ndarray) -> np.ndarray:
        """(M,) flat floor texel ``v * N + u`` of the points (x, y) (M,) each, metres, on floor faces (M,) intp."""
        # take is 4x faster than fancy indexing here; clipped as floats, the casts need no clip of their own
        top = np.float32(self.n - 0.5)
        u = np.clip((x - np.take(self.face_origin[:, 0], face)) * np.float32(1 / self.texel), 0, top).astype(np.int64)
        v = np.clip((y - np.take(self.face_origin[:, 1], face)) * np.float32(1 / self.texel), 0, top).astype(np.int64)
        return v * self.n + u

    def wall_flat(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, face: np.ndarray) -> np.ndarray:
        """(M,) flat wall texel ``column * rows + row`` of the points (x, y, z) (M,) each, metres, on wall faces."""
        tk = lambda a: np.take(a, face)  # noqa: E731
        s = (x - tk(self.wall_a[:, 0])) * tk(self.wall_e[:, 0]) + (y - tk(self.wall_a[:, 1])) * tk(self.wall_e[:, 1])
        col = np.minimum(np.maximum((s * tk(self.wall_cpm)).astype(np.int64), 0), tk(self.wall_cols) - 1)
        row = np.clip((z / self.H * self.rows).astype(np.int64), 0, self.rows - 1)
        return (tk(self.wall_start) + col) * self.rows + row


@dataclass
class FrameFuser:
    """Turns one RGB-D frame into per-tile observations and fuses them through a :class:`TileCache`."""

    store: TileStore
    cache: TileCache
    dynamic: DynamicParams = field(default_factory=DynamicParams)
    weights: WeightParams = field(default_factory=WeightParams)
    blind: bool = False  # no vehicle filter (the blind baseline)
    fusion: FusionParams = field(default_factory=FusionParams)

    def __post_init__(self) -> None:
        self.index = SampleIndex(self.store)
        self.rc = self.index.rc
        # (F + 1,) per face, shifted by one so that face -1 (no hit) reads entry 0: fused at all, and its run key
        # (the tile for floor faces, then the number of tiles plus the tile for wall faces: floors first)
        self._fused = np.r_[False, self.index.is_floor | self.index.is_wall]
        self._tiles = len(self.rc.keys)
        self._run = np.r_[-1, self.rc.face_tile + self._tiles * ~self.index.is_floor].astype(np.int32)

    def fuse(self, robot: str, seq: int, rgb: np.ndarray, depth: np.ndarray, K: Intrinsics, T_wc: np.ndarray,
             gt_mask: np.ndarray | None = None) -> dict:
        """Fuse one frame. rgb: (H, W, 3) uint8; depth: (H, W) float32 metres (0 invalid).

        A frame wider than ``fusion.max_width_px`` is binned first (:mod:`parkingtwin.binning`); the images returned
        are at the binned size, with its camera ``K``, its ``depth`` and the factor ``bin``.

        Returns the vehicle mask (h, w) bool, the model depth D_M (h, w) float32 metres, the pixels fused, the
        tiles the frame fused into (``fused``) or had fused already (``replayed``: a frame sent again), and the
        fusion weight given (``weight``); with a GT vehicle mask (H, W) bool, how much of it came from vehicle pixels
        (``vehicle_weight``) and where on the floor that went (``vehicle_floor``: tile -> (flat texels, weights)).
        """
        b = bin_factor(depth.shape[1], self.fusion.max_width_px)
        if b > 1:
            rgb, depth, K = bin_frame(rgb, depth, K, b)
            gt_mask = bin_mask(gt_mask, b) if gt_mask is not None else None
        r = self.rc.render(K, T_wc, self.dynamic.static_depth_stride)
        dm, face = r["depth"], r["face"]
        if self.blind:
            mask = np.zeros(depth.shape, bool)
            use = dm > 0
        else:
            mask = frame_mask(depth, dm, K, T_wc, self.dynamic)
            use = colour_pixels(depth, dm, mask, self.fusion, self.dynamic.dilate_px)
        face1 = face.reshape(-1) + 1
        px = np.flatnonzero(use.reshape(-1) & np.take(self._fused, face1))
        run = np.take(self._run, np.take(face1, px))
        order = np.argsort(run, kind="stable")  # each tile's floor, then each tile's wall observations: runs
        px, run = px[order], run[order]
        flat, w, lab, srgb = self._observe(rgb, depth, dm, face, K, T_wc, px, int(np.searchsorted(run, self._tiles)))
        wn = w.numpy()
        seen = wn > 0
        weight = float(wn.sum())
        on_vehicle = np.take(gt_mask, px) & seen if gt_mask is not None else None
        vehicle_weight = float(wn[on_vehicle].sum()) if gt_mask is not None else None
        cuts = np.r_[0, np.flatnonzero(np.diff(run)) + 1, len(run)]
        # runs that give no weight touch nothing (a tile seen only at grazing angles is not fused)
        runs = {int(run[a]): (a, b) for a, b in zip(cuts[:-1], cuts[1:]) if b > a and seen[a:b].any()}
        fused, replayed, vehicle_floor = [], [], {}
        sums = lambda a, b: channel_sums(lab[a:b], srgb[a:b], w[a:b], self.fusion).T  # noqa: E731  (contiguous per run)
        for tile in sorted({k % self._tiles for k in runs}):
            (fa, fb), (wa, wb) = runs.get(tile, (0, 0)), runs.get(self._tiles + tile, (0, 0))
            key = self.rc.keys[tile]
            new = self.cache.fuse(key, robot, seq, flat[fa:fb], sums(fa, fb), flat[wa:wb], sums(wa, wb))
            (fused if new else replayed).append(key)
            if gt_mask is not None and on_vehicle[fa:fb].any():  # scoring only: floor texels that took vehicle colour
                v = fa + np.flatnonzero(on_vehicle[fa:fb])
                vehicle_floor[key] = (flat[v].numpy(), wn[v])
        return {"mask": mask, "model_depth": dm, "K": K, "depth": depth, "bin": b, "pixels": int(seen.sum()),
                "tiles": len(fused) + len(replayed), "fused": fused, "replayed": replayed, "weight": weight,
                "vehicle_weight": vehicle_weight, "vehicle_floor": vehicle_floor}

    def _observe(self, rgb: np.ndarray, depth: np.ndarray, dm: np.ndarray, face: np.ndarray, K: Intrinsics,
                 T_wc: np.ndarray, px: np.ndarray, nf: int) -> tuple[torch.Tensor, ...]:
        """The observations of pixels ``px`` (M,), floor pixels first (``nf`` of them): flat texel index (M,) int64,
        weight (M,), CIELAB (M, 3) and sRGB (M, 3) in [0, 1], all torch on the CPU."""
        f = np.take(face, px).astype(np.intp)
        t = np.take(dm, px)
        # the points, by columns: direction R (rx, ry, 1) from the camera's rays, times the z-depth t
        rays = camera_rays(K)
        rx, ry = np.take(rays[:, 0], px), np.take(rays[:, 1], px)
        R, eye = T_wc[:3, :3].astype(np.float32), T_wc[:3, 3].astype(np.float32)
        x, y, z = ((R[j, 0] * rx + R[j, 1] * ry + R[j, 2]) * t + eye[j] for j in range(3))
        # incidence from the face's plane n . x = c: n . d = (c - n . eye) / t, so cos = |c - n . eye| / distance
        dist = t * np.sqrt(rx * rx + ry * ry + 1)
        offset = np.abs(self.rc.face_plane[:, 3] - self.rc.face_plane[:, :3] @ eye)
        cos_inc = np.take(offset, f) / np.maximum(dist, 1e-9)
        grad = np.take(depth_gradient(depth, dm), px)
        q = image_quality(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), self.weights)
        w = fusion_weights(torch.from_numpy(cos_inc), torch.from_numpy(dist), torch.from_numpy(grad), q, self.weights)
        srgb = np.multiply(np.take(rgb.reshape(-1, 3), px, axis=0), np.float32(1 / 255), dtype=np.float32)
        flat = np.concatenate([self.index.floor_flat(x[:nf], y[:nf], f[:nf]),
                               self.index.wall_flat(x[nf:], y[nf:], z[nf:], f[nf:])])
        return torch.from_numpy(flat), w, torch.from_numpy(lab_from_srgb(srgb)), torch.from_numpy(srgb)

"""Rendering a frame: Open3D ray casting of the static scene and the vehicles, lamp-grid lighting with falloff, an
entrance zone, auto-exposure with jumps, vignetting, floor highlights, and a stereo-like depth sensor."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d
import torch
from scipy.spatial import cKDTree

from ..camera import Intrinsics, pixel_rays
from .materials import FloorAlbedo, value_noise, wall_albedo
from .scene import PART_CABIN, PART_WHEEL, Kind, Lamp, StaticScene, Vehicle, vehicle_mesh

__all__ = ["LightParams", "SensorParams", "Renderer", "srgb_encode"]


@dataclass(frozen=True)
class LightParams:
    lamp_power: float = 2.2  # radiant intensity of a lamp (linear units)
    ambient: float = 0.025
    entrance_ev: float = 3.5  # the entrance zone is this much brighter than the deep zone
    entrance_radius_m: float = 14.0
    lamp_reach_m: float = 12.0  # farther lamps add under 0.3 % each
    ae_target: float = 0.20  # auto-exposure aims the mean linear value here
    ae_adapt: float = 0.7  # and compensates only this share of a brightness change (in EV)
    ae_jump_ev: float = 1.5  # sudden exposure jumps up to this size
    ae_jump_share: float = 0.08
    vignette: float = 0.35  # relative fall-off at the image corners
    highlights: bool = True
    reference_ev: float = 1.0  # the exposure of the GT views (the frames' auto-exposure moves around it)


@dataclass(frozen=True)
class SensorParams:
    depth_k: float = 6e-4  # depth sigma = k z^2 (6 cm at 10 m)
    max_range_m: float = 20.0
    flying_share: float = 0.6
    hole_dark: float = 0.03  # linear brightness under which stereo matching fails
    hole_textureless: float = 0.006
    colour_sigma: float = 0.01
    shot: float = 0.012
    blur_share: float = 0.08
    blur_px: int = 11


def _srgb_lut(n: int = 1 << 14) -> np.ndarray:
    x = (np.arange(n) + 0.5) / n
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return (s * 255 + 0.5).astype(np.uint8)


_LUT = _srgb_lut()


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear [0, 1] -> 8-bit sRGB (a 16k-entry table: within one code value of the exact curve)."""
    return _LUT[np.clip((linear * len(_LUT)).astype(np.int32), 0, len(_LUT) - 1)]


class Renderer:
    """Renders frames of one scene. Face ids of the static scene index its kind and segment arrays."""

    def __init__(self, scene: StaticScene, lamps: list[Lamp], floor: FloorAlbedo, seed: int, entrance_xy: np.ndarray,
                 light: LightParams = LightParams(), sensor: SensorParams = SensorParams()) -> None:
        self.scene, self.floor, self.seed, self.light, self.sensor = scene, floor, seed, light, sensor
        self.entrance = np.asarray(entrance_xy, float)
        self.lamps_on = np.array([(l.x, l.y) for l in lamps if l.on]).reshape(-1, 2)
        self.lamps_all = np.array([(l.x, l.y, l.on) for l in lamps]).reshape(-1, 3)
        self.lamp_tree = cKDTree(self.lamps_all[:, :2]) if len(lamps) else None
        self.rc = o3d.t.geometry.RaycastingScene()
        self.rc.add_triangles(o3d.core.Tensor(scene.vertices.astype(np.float32)), o3d.core.Tensor(scene.faces.astype(np.uint32)))

    # -- geometry -------------------------------------------------------------------------------------------
    def _cast(self, origins: np.ndarray, dirs: np.ndarray, vehicles: list[Vehicle], frame: int, with_vehicles: bool):
        rays = o3d.core.Tensor(np.concatenate([origins, dirs], 1))
        hit = self.rc.cast_rays(rays)
        t = hit["t_hit"].numpy()
        prim = hit["primitive_ids"].numpy().astype(np.int64)
        normal = hit["primitive_normals"].numpy()
        miss = ~np.isfinite(t)
        prim[miss] = 0
        vid = np.full(len(t), -1, np.int64)
        part = np.zeros(len(t), np.int8)
        if with_vehicles:
            meshes = [(v, vehicle_mesh(v, frame)) for v in vehicles]
            meshes = [(v, m) for v, m in meshes if m is not None and np.linalg.norm(m[0][:, :2].mean(0) - origins[0, :2]) < 35]
            if meshes:
                dyn = o3d.t.geometry.RaycastingScene()
                owner, parts = [], []
                for v, (mv, mf, mp) in meshes:
                    dyn.add_triangles(o3d.core.Tensor(mv.astype(np.float32)), o3d.core.Tensor(mf.astype(np.uint32)))
                    owner.append(np.full(len(mf), v.id))
                    parts.append(mp)
                hd = dyn.cast_rays(rays)
                td = hd["t_hit"].numpy()
                closer = np.isfinite(td) & (td < np.where(np.isfinite(t), t, np.inf))
                gid = hd["geometry_ids"].numpy().astype(np.int64)
                pid = hd["primitive_ids"].numpy().astype(np.int64)
                t = np.where(closer, td, t)
                normal = np.where(closer[:, None], hd["primitive_normals"].numpy(), normal)
                offset = np.cumsum([0] + [len(o) for o in owner[:-1]])
                flat = offset[gid[closer]] + pid[closer]
                vid[closer] = np.concatenate(owner)[flat]
                part[closer] = np.concatenate(parts)[flat]
        return t, prim, normal, vid, part

    # -- appearance -------------------------------------------------------------------------------------------
    def _albedo(self, xyz: np.ndarray, prim: np.ndarray, vid: np.ndarray, part: np.ndarray, vehicles: list[Vehicle],
                valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sc = self.scene
        n = len(xyz)
        albedo = np.zeros((n, 3), np.float32)
        emission = np.zeros(n, np.float32)
        kind = np.where(vid >= 0, -1, sc.kind[prim])
        kind[~valid] = -2
        fl = kind == Kind.FLOOR
        albedo[fl] = self.floor(xyz[fl, :2])
        wl = (kind == Kind.WALL) | (kind == Kind.COLUMN)
        if wl.any():
            albedo[wl] = wall_albedo(xyz[wl, :2], xyz[wl, 2], sc.segment[prim[wl]], sc.segments, kind[wl] == Kind.COLUMN, self.seed)
        ce = kind == Kind.CEILING
        albedo[ce] = (0.50, 0.50, 0.49)
        if ce.any() and len(self.lamps_all):
            idx = np.flatnonzero(ce)
            _, k = self.lamp_tree.query(xyz[idx, :2])
            d = np.abs(xyz[idx, :2] - self.lamps_all[k, :2])
            in_lamp = (d[:, 0] < 0.6) & (d[:, 1] < 0.12)
            albedo[idx[in_lamp]] = (0.85, 0.85, 0.85)
            emission[idx[in_lamp & (self.lamps_all[k, 2] > 0)]] = 6.0
        albedo[kind == Kind.CURB] = (0.70, 0.60, 0.12)
        albedo[kind == Kind.PIPE] = (0.50, 0.10, 0.08)
        ve = kind == -1
        if ve.any():
            colours = np.array([v.colour for v in vehicles], np.float32)
            albedo[ve] = colours[vid[ve]]
            albedo[ve & (part == PART_CABIN)] = (0.05, 0.06, 0.08)  # glass
            albedo[ve & (part == PART_WHEEL)] = (0.03, 0.03, 0.03)
        return albedo, emission

    def _irradiance(self, xyz: np.ndarray, normal: np.ndarray, eye: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Irradiance from the lamps within reach (cosine at the surface and at the downward lamp, inverse square),
        ambient light and the entrance zone; and the floor highlights (Blinn-Phong). All (N,) float32."""
        L = self.light
        E = np.full(len(xyz), L.ambient, np.float32)
        spec = np.zeros(len(xyz), np.float32)
        near = self.lamps_on[np.linalg.norm(self.lamps_on - eye[:2], axis=1) < L.lamp_reach_m] if len(self.lamps_on) else self.lamps_on
        idx = np.flatnonzero(valid)
        if len(near) and len(idx):
            px, py, pz = (torch.from_numpy(np.ascontiguousarray(xyz[idx, k], np.float32)) for k in range(3))
            nx, ny, nz = (torch.from_numpy(np.ascontiguousarray(normal[idx, k], np.float32)) for k in range(3))
            vx, vy, vz = (float(eye[k]) - c for k, c in enumerate((px, py, pz)))
            vn = torch.sqrt(vx * vx + vy * vy + vz * vz).clamp_min(1e-6)
            vx, vy, vz = vx / vn, vy / vn, vz / vn
            e = torch.zeros_like(px)
            sp = torch.zeros_like(px)
            lz = self.scene.height - 0.05
            for lx, ly in near:  # a handful of lamps, each a few vector ops over all pixels
                wx, wy, wz = float(lx) - px, float(ly) - py, lz - pz
                d2 = (wx * wx + wy * wy + wz * wz).clamp_min(0.25)
                inv = d2.rsqrt()
                wx, wy, wz = wx * inv, wy * inv, wz * inv
                cos_l = wz.clamp_min(0)  # the lamp shines downwards
                k = L.lamp_power * cos_l / d2
                e += k * (nx * wx + ny * wy + nz * wz).clamp_min(0)
                if L.highlights:
                    hx, hy, hz = wx + vx, wy + vy, wz + vz
                    hn = torch.sqrt(hx * hx + hy * hy + hz * hz).clamp_min(1e-6)
                    sp += 0.25 * k * (((nx * hx + ny * hy + nz * hz) / hn).clamp(0, 1) ** 80)
            E[idx] += e.numpy()
            spec[idx] = sp.numpy()
        dist = np.linalg.norm(xyz[:, :2] - self.entrance[None], axis=1)
        E += (2.0 ** L.entrance_ev - 1.0) * 0.09 * np.exp(-dist / L.entrance_radius_m)
        return E, spec

    def _lighting(self, xyz: np.ndarray, normal: np.ndarray, eye: np.ndarray, valid: np.ndarray, H: int, W: int):
        """:meth:`_irradiance` on every other pixel, upsampled, and exact where normals or depth change (edges)."""
        grid = lambda a: a.reshape(H, W, *a.shape[1:])
        sub = lambda a: np.ascontiguousarray(grid(a)[::2, ::2]).reshape(-1, *a.shape[1:])
        h2, w2 = (H + 1) // 2, (W + 1) // 2
        e2, s2 = self._irradiance(sub(xyz), sub(normal), eye, sub(valid))
        E = cv2.resize(e2.reshape(h2, w2), (W, H), interpolation=cv2.INTER_LINEAR).reshape(-1)
        spec = cv2.resize(s2.reshape(h2, w2), (W, H), interpolation=cv2.INTER_LINEAR).reshape(-1)
        n = grid(normal)
        z = grid(np.linalg.norm(xyz - eye, axis=1).astype(np.float32))
        edge = np.zeros((H, W), np.uint8)
        edge[:, 1:] |= (np.abs(n[:, 1:] - n[:, :-1]).sum(-1) > 0.05) | (np.abs(z[:, 1:] - z[:, :-1]) > 0.05 * z[:, 1:])
        edge[1:, :] |= (np.abs(n[1:] - n[:-1]).sum(-1) > 0.05) | (np.abs(z[1:] - z[:-1]) > 0.05 * z[1:])
        idx = np.flatnonzero(cv2.dilate(edge, np.ones((5, 5), np.uint8)).reshape(-1) & valid)
        if len(idx):
            E[idx], spec[idx] = self._irradiance(xyz[idx], normal[idx], eye, np.ones(len(idx), bool))
        return E, spec

    # -- a frame ----------------------------------------------------------------------------------------------
    def render(self, K: Intrinsics, T_wc: np.ndarray, frame: int, vehicles: list[Vehicle], rng: np.random.Generator,
               prev_ev: float | None = None) -> dict:
        """Colour, sensor depth, vehicle mask and the reference views of one frame.

        Returns: rgb (H, W, 3) uint8, depth_mm (H, W) uint16, mask (H, W) bool, static_rgb (H, W, 3) uint8 (the static
            scene under the lot's lighting at the reference exposure),
            depth_true (H, W) float32 metres (vehicles included), ev (the exposure in EV), blurred (bool).
        """
        H, W = K.height, K.width
        o, d = pixel_rays(K, T_wc)
        t, prim, normal, vid, part = self._cast(o, d, vehicles, frame, True)
        valid = np.isfinite(t)
        xyz = o + d * np.where(valid, t, 0)[:, None]
        albedo, emission = self._albedo(xyz, prim, vid, part, vehicles, valid)
        E, spec = self._lighting(xyz, normal, T_wc[:3, 3], valid, H, W)
        radiance = albedo * E[:, None] + (emission + spec)[:, None]
        radiance[~valid] = 0.0
        # auto-exposure on the mean of the frame, partial, with occasional jumps
        mean = float(np.mean(radiance)) + 1e-6
        ev = self.light.ae_adapt * np.log2(self.light.ae_target / mean)
        if rng.random() < self.light.ae_jump_share:
            ev += rng.uniform(-self.light.ae_jump_ev, self.light.ae_jump_ev)
        lin = radiance * (2.0 ** ev) * self.vignette(H, W).reshape(-1, 1)
        S = self.sensor
        lin = lin + rng.normal(0, 1, lin.shape).astype(np.float32) * (S.colour_sigma + S.shot * np.sqrt(np.clip(lin, 0, None)))
        rgb = srgb_encode(lin).reshape(H, W, 3)
        blurred = bool(rng.random() < S.blur_share)
        if blurred:
            rgb = cv2.blur(rgb, (S.blur_px, 1))
        # reference view (what the twin should show): the static scene under the lot's own lamps and daylight, at the
        # fixed reference exposure, without vehicles, view-dependent highlights, vignetting or noise; only the rays
        # that met a vehicle are cast again, through the static scene alone
        mask = (vid >= 0).reshape(H, W)
        a_s, e_s, em_s = albedo.copy(), E.copy(), emission.copy()
        sel = np.flatnonzero(vid >= 0)
        if len(sel):
            ts, ps, ns, _, _ = self._cast(o[sel], d[sel], vehicles, frame, False)
            vs = np.isfinite(ts)
            xs = o[sel] + d[sel] * np.where(vs, ts, 0)[:, None]
            a_sel, em_sel = self._albedo(xs, ps, np.full(len(sel), -1), np.zeros(len(sel), np.int8), vehicles, vs)
            a_s[sel] = np.where(vs[:, None], a_sel, 0)
            em_s[sel] = em_sel
            e_s[sel] = self._irradiance(xs, ns, T_wc[:3, 3], vs)[0]
        a_s = (a_s * e_s[:, None] + em_s[:, None]) * (2.0 ** self.light.reference_ev)
        static_rgb = srgb_encode(a_s).reshape(H, W, 3)
        z = np.where(valid, t, 0).reshape(H, W).astype(np.float32)
        depth = self._depth_sensor(z, lin.reshape(H, W, 3), albedo.reshape(H, W, 3), rng)
        return {"rgb": rgb, "depth_mm": depth, "mask": mask, "static_rgb": static_rgb, "depth_true": z,
                "ev": float(ev), "blurred": blurred, "vehicle_ids": np.unique(vid[vid >= 0]).tolist()}

    def vignette(self, H: int, W: int) -> np.ndarray:
        """(H, W) float32 relative attenuation of the lens (1 at the centre)."""
        yy, xx = np.meshgrid(np.linspace(-1, 1, H), np.linspace(-1, 1, W), indexing="ij")
        return (1.0 - self.light.vignette * (xx ** 2 + yy ** 2) / 2).astype(np.float32)

    def _depth_sensor(self, z: np.ndarray, lin: np.ndarray, albedo: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        S = self.sensor
        H, W = z.shape
        noisy = z + rng.normal(0, 1, z.shape).astype(np.float32) * S.depth_k * z * z
        # flying pixels: across depth edges, a share of pixels take a depth between the two sides
        zmax = cv2.dilate(z, np.ones((3, 3), np.uint8))
        zmin = cv2.erode(np.where(z > 0, z, 1e3).astype(np.float32), np.ones((3, 3), np.uint8))
        edge = (zmax - zmin > 0.3) & (z > 0)
        fly = edge & (rng.random(z.shape) < S.flying_share)
        alpha = rng.random(z.shape).astype(np.float32)
        noisy = np.where(fly, zmin + alpha * (zmax - zmin), noisy)
        # holes: dark pixels, and textureless patches in blobs
        lum = lin.mean(2)
        gray = albedo.mean(2)
        grad = np.abs(cv2.Sobel(cv2.GaussianBlur(gray, (5, 5), 0), cv2.CV_32F, 1, 0)) + np.abs(cv2.Sobel(cv2.GaussianBlur(gray, (5, 5), 0), cv2.CV_32F, 0, 1))
        blobs = value_noise((H, W), max(8, W // 20), rng) > 0.2
        hole = (lum < S.hole_dark) & (rng.random(z.shape) < 0.8)
        hole |= (grad < S.hole_textureless) & blobs
        out = np.where((noisy > 0.2) & (noisy < S.max_range_m) & ~hole & (z > 0), noisy, 0)
        return np.round(out * 1000).astype(np.uint16)

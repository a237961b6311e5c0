"""Rendering a frame: ray casting of the static garage and the vehicles, the light of :mod:`.lighting`, auto-exposure
with jumps, vignetting, sensor noise and blur, and a stereo-like depth sensor.

Visibility is Open3D's ray casting by the patch scheme of :func:`parkingtwin.geometry.raycast.strided_cast`: one ray
in 4 x 4 pixels and the exact plane depth wherever four neighbouring rays meet one planar patch (the floor, a wall
segment's quad, one face of a curb or of a car's box); every pixel is cast only where the patch changes. The vehicles
near the camera are a small scene of their own, cast the same way; the nearer hit wins. The static garage's diffuse
light comes from lightmaps; the vehicles' light and the highlights are computed at the cast grid, interpolated across
the cells whose four corners meet one patch and exact elsewhere. ``benchmarks/bench_sim.py`` measures it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from ..camera import Intrinsics, camera_rays
from ..geometry.raycast import face_planes, grid_coordinates, open3d_caster, strided_cast, uniform_pixels
from .lighting import Lamps, LightParams, WallLightmap, ceiling_atlas, floor_atlas
from .materials import FloorAlbedo, WallAlbedo, value_noise
from .scene import PART_CABIN, PART_WHEEL, Fleet, Kind, Lamp, StaticScene, Vehicle

__all__ = ["LightParams", "RenderOptions", "SensorParams", "Renderer", "srgb_encode"]

_VEHICLE_REACH_M = 35.0  # vehicles farther from the camera are not rendered
_UPWARD = 0.3  # surfaces whose normal's z exceeds this get highlights (floor, roofs, bonnets, windscreens)
# pixels shaded at a time: a strip's temporaries stay in the core's cache (3x faster than whole frames; 40,000 and
# 120,000 measured alike with two processes rendering)
_STRIP_PX = 80_000


def _strips(H: int, W: int):
    """(rows, flat pixel slice) of the strips of whole rows an (H, W) image is shaded in."""
    step = max(1, _STRIP_PX // W)
    for r0 in range(0, H, step):
        r1 = min(H, r0 + step)
        yield slice(r0, r1), slice(r0 * W, r1 * W)


@dataclass
class _Hits:
    """What the rays of one frame meet, per pixel (N,): the static garage's z-depth ``zs`` and face ``fs`` (-1:
    none); the nearer hit's z-depth ``z`` and face ``face`` (into ``normal``; vehicle faces after the static ones),
    ``veh`` where that is a vehicle, ``uniform`` where the pixel's cell meets one patch at its four corners; per
    face of this frame's vehicles its ``owner`` and ``part``; the cast ``grid`` (pixels) and its ``grid_shape``."""

    zs: np.ndarray
    fs: np.ndarray
    z: np.ndarray
    face: np.ndarray
    veh: np.ndarray
    uniform: np.ndarray | None
    normal: np.ndarray
    owner: np.ndarray | None
    part: np.ndarray | None
    grid: np.ndarray
    grid_shape: tuple[int, int]
_NOISE_BANK = 1 << 23  # standard normals drawn once per renderer; each frame takes its noise at a random offset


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
    x = np.multiply(linear, np.float32(len(_LUT)), dtype=np.float32)
    np.clip(x, 0, len(_LUT) - 1, out=x)
    return np.take(_LUT, x.astype(np.int32))


@functools.lru_cache(maxsize=4)
def _vignette(H: int, W: int, strength: float) -> np.ndarray:
    yy, xx = np.meshgrid(np.linspace(-1, 1, H), np.linspace(-1, 1, W), indexing="ij")
    v = (1.0 - strength * (xx ** 2 + yy ** 2) / 2).astype(np.float32)
    v.flags.writeable = False
    return v


@dataclass(frozen=True)
class RenderOptions:
    """How frames are rendered: the ``light`` and the ``sensor`` models, the cast grid's ``stride`` (1 casts every
    pixel) and ``threads`` for the ray casting (0: all cores)."""

    light: LightParams = LightParams()
    sensor: SensorParams = SensorParams()
    stride: int = 4
    threads: int = 0


class Renderer:
    """Renders frames of one scene (its static garage lit by ``lamps``, daylight from ``entrance_xy`` (2,) metres,
    and its ``vehicles``), as ``options`` say."""

    def __init__(self, scene: StaticScene, lamps: list[Lamp], floor: FloorAlbedo, seed: int, entrance_xy: np.ndarray,
                 vehicles: list[Vehicle] = (), options: RenderOptions = RenderOptions()) -> None:
        light, sensor = options.light, options.sensor
        self.scene, self.floor, self.seed, self.light, self.sensor = scene, floor, seed, light, sensor
        self.stride, self.threads = options.stride, options.threads
        self.lamps = Lamps(lamps, light, scene.height - 0.05, entrance_xy)
        self.fleet = Fleet(list(vehicles))
        self.colours = np.array([v.colour for v in vehicles], np.float32).reshape(-1, 3)
        self.ids = np.array([v.id for v in vehicles], np.uint16)
        rc = o3d.t.geometry.RaycastingScene()
        rc.add_triangles(
            o3d.core.Tensor(scene.vertices.astype(np.float32)), o3d.core.Tensor(scene.faces.astype(np.uint32))
        )
        self._rc, self._cast = rc, open3d_caster(rc, self.threads)
        self.plane = face_planes(scene.vertices, scene.faces)
        self.normals = np.ascontiguousarray(self.plane[:, :3])
        self.patch1 = np.r_[-1, scene.patch].astype(np.int32)
        self.kind1 = np.r_[-2, scene.kind].astype(np.int8)  # by face + 1; -2: no hit
        self.seg1 = np.r_[-1, scene.segment].astype(np.int64)
        self.walls = WallAlbedo(scene.segments, seed)
        x0, y0 = scene.vertices[:, :2].min(0)
        x1, y1 = scene.vertices[:, :2].max(0)
        self.atlas = floor_atlas(floor, self.lamps, (x0, y0, x1, y1))
        self.ceiling = ceiling_atlas(self.lamps, (x0, y0, x1, y1))
        self.wall_light = WallLightmap(scene.segments, scene.height, self.lamps)
        self.noise = np.random.default_rng([seed, 7]).standard_normal(_NOISE_BANK, dtype=np.float32)

    # -- geometry -------------------------------------------------------------------------------------------
    def _rays(self, K: Intrinsics, T_wc: np.ndarray) -> np.ndarray:
        """(3, H*W) float32 world ray directions, scaled so that t along them is z-depth."""
        return T_wc[:3, :3].astype(np.float32) @ _rays_t(K)

    def _vehicles(self, K: Intrinsics, T_wc: np.ndarray, frame: int) -> tuple | None:
        """The vehicles' hits (StridedHits), face planes, and owner and part per face; None when none is near."""
        V, F, owner, part = self.fleet.at(frame, T_wc[:2, 3], _VEHICLE_REACH_M)
        if not len(F):
            return None
        roi = _projected_boxes(V.reshape(-1, 48, 3), K, T_wc)
        if not roi.any():
            return None
        rc = o3d.t.geometry.RaycastingScene()
        rc.add_triangles(o3d.core.Tensor(V), o3d.core.Tensor(F))
        plane = face_planes(V, F)
        patch1 = np.r_[-1, np.arange(len(F)) // 2].astype(np.int32)  # a box face is two consecutive triangles
        hits = strided_cast(open3d_caster(rc, self.threads), plane, patch1, K, T_wc, self.stride, roi)
        return hits, plane, patch1, owner, part

    # -- appearance -------------------------------------------------------------------------------------------
    def _static(self, x: np.ndarray, y: np.ndarray, z: np.ndarray, face: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Radiance (N, 3) (emission included, highlights not) and grey albedo (N,) of the static hits at (x, y, z)
        (N,) each on ``face`` (N,) (-1: none)."""
        L = self.lamps
        kind = np.take(self.kind1, face + 1)
        rad = np.zeros((len(x), 3), np.float32)
        grey = np.zeros(len(x), np.float32)
        fl = np.flatnonzero(kind == Kind.FLOOR)
        if len(fl):
            look = self.atlas.lookup(np.take(x, fl), np.take(y, fl))
            rad[fl], grey[fl] = look[:, :3], look[:, 3]
        wl = np.flatnonzero((kind == Kind.WALL) | (kind == Kind.COLUMN))
        if len(wl):
            wx, wy, wz = np.take(x, wl), np.take(y, wl), np.take(z, wl)
            seg = np.take(self.seg1, np.take(face, wl) + 1)
            s = self.walls.along(wx, wy, seg)
            albedo = self.walls(s, wz, seg, np.take(kind, wl) == Kind.COLUMN)
            rad[wl] = albedo * self.wall_light.lookup(seg, s, wz)[:, None]
            grey[wl] = albedo @ np.full(3, 1 / 3, np.float32)
        ce = np.flatnonzero(kind == Kind.CEILING)
        if len(ce):
            look = self.ceiling.lookup(np.take(x, ce), np.take(y, ce))
            rad[ce], grey[ce] = look[:, :3], look[:, 3]
        for k, rgb in ((Kind.CURB, (0.70, 0.60, 0.12)), (Kind.PIPE, (0.50, 0.10, 0.08))):
            sel = np.flatnonzero(kind == k)
            if len(sel):  # few pixels: lit exactly
                P = np.stack([np.take(x, sel), np.take(y, sel), np.take(z, sel)], 1)
                E = L.light(P, np.take(self.normals, np.take(face, sel), axis=0))[0] + L.daylight(P[:, 0], P[:, 1])
                rad[sel] = np.array(rgb, np.float32) * E[:, None]
                grey[sel] = float(np.mean(rgb))
        return rad, grey

    # -- a frame ----------------------------------------------------------------------------------------------
    def _hits(self, K: Intrinsics, T_wc: np.ndarray, frame: int, with_vehicles: bool) -> _Hits:
        """What every ray of the frame meets: the static garage and, nearer, the vehicles near the camera."""
        H, W = K.height, K.width
        st = strided_cast(self._cast, self.plane, self.patch1, K, T_wc, self.stride)
        zs = np.where(st.face >= 0, st.t, np.float32(0))
        patch = np.take(self.patch1, st.face[st.grid] + 1)
        h = _Hits(zs, st.face, zs, st.face, np.zeros(H * W, bool), None, self.normals, None, None, st.grid,
                  st.grid_shape)
        dyn = self._vehicles(K, T_wc, frame) if with_vehicles else None
        if dyn is not None:
            hits, plane, patch1, h.owner, h.part = dyn
            h.veh = hits.t < st.t
            if h.veh.any():
                h.z = np.where(h.veh, hits.t, zs)
                h.face = np.where(h.veh, hits.face + len(self.plane), st.face)
                h.normal = np.concatenate([self.normals, plane[:, :3]])
                on_vehicle = np.take(h.veh, st.grid)
                patch = np.where(on_vehicle, np.take(patch1, hits.face[st.grid] + 1) + len(self.patch1), patch)
        h.uniform = uniform_pixels(patch.reshape(st.grid_shape), self.stride, H, W)
        return h

    def _lit(self, P: np.ndarray, faces: np.ndarray, on_vehicle: np.ndarray, normal: np.ndarray,
             eye: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-frame light at points ``P`` (M, 3) on ``faces`` (M,) of the ``normal`` table: the lamps' irradiance
        where ``on_vehicle`` (M,) and everywhere the highlights; E (M,), spec (M,)."""
        E, S = np.zeros(len(P), np.float32), np.zeros(len(P), np.float32)
        N = np.take(normal, faces, axis=0)
        v, o = np.flatnonzero(on_vehicle), np.flatnonzero(~on_vehicle)
        E[v], S[v] = self.lamps.light(P[v], N[v], eye)
        S[o] = self.lamps.light(P[o], N[o], eye, diffuse=False)[1]
        return E, S

    def _grid_light(self, h: _Hits, d: np.ndarray, eye: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Lamp irradiance and highlights (gh, gw) at the cast grid's pixels that are lit per frame (zero elsewhere)."""
        nz1 = np.r_[np.float32(0), h.normal[:, 2]]
        on_vehicle = np.take(h.veh, h.grid)
        need = on_vehicle | (np.take(nz1, np.take(h.face, h.grid) + 1) > _UPWARD)
        g = h.grid[need]
        E, S = np.zeros(h.grid.shape, np.float32), np.zeros(h.grid.shape, np.float32)
        P = eye + (d[:, g] * np.take(h.z, g)).T
        E[need], S[need] = self._lit(P, np.take(h.face, g), on_vehicle[need], h.normal, eye)
        return E.reshape(h.grid_shape), S.reshape(h.grid_shape)

    def _shade(self, h: _Hits, sl: slice, rows: slice, d: np.ndarray, eye: np.ndarray, grid_light: tuple,
               K: Intrinsics, out: tuple) -> None:
        """Shade the pixels ``sl`` (the image rows ``rows``): static radiance, vehicles, per-frame light, highlights,
        into ``out`` = (radiance (N, 3), static radiance (N, 3), grey albedo (N,))."""
        radiance, rad_s, grey = out
        dx, dy, dz = d[0, sl], d[1, sl], d[2, sl]
        zs = h.zs[sl]
        rs, grey[sl] = self._static(eye[0] + dx * zs, eye[1] + dy * zs, eye[2] + dz * zs, h.fs[sl])
        rad_s[sl] = rs
        veh, face, z = h.veh[sl], h.face[sl], h.z[sl]
        need = veh | (np.take(np.r_[np.float32(0), h.normal[:, 2]], face + 1) > _UPWARD)
        if not need.any():
            radiance[sl] = rs
            return
        gu, gv = grid_coordinates(K.width, K.height, self.stride)
        E = cv2.remap(grid_light[0], gu[rows], gv[rows], cv2.INTER_LINEAR).reshape(-1)
        S = cv2.remap(grid_light[1], gu[rows], gv[rows], cv2.INTER_LINEAR).reshape(-1)
        # exact where a vehicle's cell meets another patch; elsewhere (the floor at a wall's foot) highlights are
        # interpolated, fading over the cell
        ex = np.flatnonzero(veh & ~h.uniform[sl])
        if len(ex):
            zx = np.take(z, ex)
            P = np.stack(
                [eye[0] + np.take(dx, ex) * zx, eye[1] + np.take(dy, ex) * zx, eye[2] + np.take(dz, ex) * zx], 1
            )
            E[ex], S[ex] = self._lit(P, np.take(face, ex), np.ones(len(ex), bool), h.normal, eye)
        rad = rs.copy()
        v = np.flatnonzero(veh)
        if len(v):
            f = np.take(face, v) - len(self.plane)
            albedo = np.take(self.colours, np.take(h.owner, f), axis=0)
            part = np.take(h.part, f)
            albedo[part == PART_CABIN] = (0.05, 0.06, 0.08)  # glass
            albedo[part == PART_WHEEL] = (0.03, 0.03, 0.03)
            zv = np.take(z, v)
            day = self.lamps.daylight(eye[0] + np.take(dx, v) * zv, eye[1] + np.take(dy, v) * zv)
            rad[v] = albedo * (np.take(E, v) + day)[:, None]
            grey[sl][v] = albedo @ np.full(3, 1 / 3, np.float32)
        if self.light.highlights:
            rad += np.where(need, S, np.float32(0))[:, None]
        radiance[sl] = rad

    def render(self, K: Intrinsics, T_wc: np.ndarray, frame: int, rng: np.random.Generator,
               with_vehicles: bool = True) -> dict:
        """Colour, sensor depth, vehicle mask and the reference views of one frame.

        Returns: rgb (H, W, 3) uint8, depth_mm (H, W) uint16, mask (H, W) bool, vehicle (H, W) uint16 (the id + 1 of
            the vehicle at each pixel, 0 none), static_rgb (H, W, 3) uint8 (the static
            scene under the lot's lighting at the reference exposure),
            depth_true (H, W) float32 metres (vehicles included), ev (the exposure in EV), blurred (bool).
        """
        H, W = K.height, K.width
        eye = T_wc[:3, 3].astype(np.float32)
        d = self._rays(K, T_wc)
        h = self._hits(K, T_wc, frame, with_vehicles)
        light = self._grid_light(h, d, eye)
        out = (np.empty((H * W, 3), np.float32), np.empty((H * W, 3), np.float32), np.empty(H * W, np.float32))
        for rows, sl in _strips(H, W):
            self._shade(h, sl, rows, d, eye, light, K, out)
        instance = np.zeros(H * W, np.uint16)  # each vehicle pixel: its vehicle's id + 1
        if h.veh.any():
            instance[h.veh] = self.ids[np.take(h.owner, h.face[h.veh] - len(self.plane))] + 1
        return self._sensor(K, *out, h.z, instance, rng)

    def _sensor(self, K: Intrinsics, radiance: np.ndarray, rad_s: np.ndarray, grey: np.ndarray, z: np.ndarray,
                instance: np.ndarray, rng: np.random.Generator) -> dict:
        """The camera (auto-exposure, vignetting, noise, blur) and the depth sensor on the scene's radiance (N, 3)."""
        H, W, L, S = K.height, K.width, self.light, self.sensor
        # auto-exposure on the mean of the frame, partial, with occasional jumps
        mean = float(radiance.mean(dtype=np.float64)) + 1e-6
        ev = L.ae_adapt * np.log2(L.ae_target / mean)
        if rng.random() < L.ae_jump_share:
            ev += rng.uniform(-L.ae_jump_ev, L.ae_jump_ev)
        gain = _vignette(H, W, L.vignette).reshape(-1) * np.float32(2.0 ** ev)
        noise = self._noise(rng, 3 * H * W)
        rgb, static_rgb = np.empty((H * W, 3), np.uint8), np.empty((H * W, 3), np.uint8)
        lum = np.empty(H * W, np.float32)
        third, ref = np.full(3, 1 / 3, np.float32), np.float32(2.0 ** L.reference_ev)
        for _, sl in _strips(H, W):
            lin = radiance[sl] * gain[sl, None]
            sigma = np.sqrt(np.maximum(lin, 0))
            sigma *= np.float32(S.shot)
            sigma += np.float32(S.colour_sigma)
            sigma *= noise[3 * sl.start: 3 * sl.stop].reshape(-1, 3)
            lin += sigma
            rgb[sl] = srgb_encode(lin)
            lum[sl] = lin @ third
            # reference view (what the twin should show): the static scene under the lot's own lamps and daylight,
            # at the fixed reference exposure, without vehicles, view-dependent highlights, vignetting or noise
            static_rgb[sl] = srgb_encode(rad_s[sl] * ref)
        rgb = rgb.reshape(H, W, 3)
        blurred = bool(rng.random() < S.blur_share)
        if blurred:
            rgb = cv2.blur(rgb, (S.blur_px, 1))
        zt = z.reshape(H, W)
        depth = self._depth_sensor(zt, lum.reshape(H, W), grey.reshape(H, W), rng)
        return {"rgb": rgb, "depth_mm": depth, "mask": instance.reshape(H, W) > 0, "vehicle": instance.reshape(H, W),
                "static_rgb": static_rgb.reshape(H, W, 3), "depth_true": zt, "ev": float(ev), "blurred": blurred}

    def _noise(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """(n,) standard normals: the renderer's bank at a random offset (a fresh draw when the bank is too short)."""
        if n > len(self.noise):
            return rng.standard_normal(n, dtype=np.float32)
        o = int(rng.integers(0, len(self.noise) - n + 1))
        return self.noise[o: o + n]

    def vignette(self, H: int, W: int) -> np.ndarray:
        """(H, W) float32 relative attenuation of the lens (1 at the centre)."""
        return _vignette(H, W, self.light.vignette).copy()

    def _depth_sensor(self, z: np.ndarray, lum: np.ndarray, grey: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Stereo-like depth: noise growing with z^2, flying pixels at depth edges, holes on dark pixels and on
        textureless blobs (grey albedo gradient), and the range limit. z, lum (linear), grey: (H, W) float32.
        Returns (H, W) uint16 millimetres, 0 invalid."""
        S = self.sensor
        H, W = z.shape
        kernel = np.ones((3, 3), np.uint8)
        zmax = cv2.dilate(z, kernel).reshape(-1)
        zmin = cv2.erode(np.where(z > 0, z, np.float32(1e3)), kernel).reshape(-1)
        blur = cv2.GaussianBlur(grey, (5, 5), 0)
        gx, gy = (np.abs(cv2.Sobel(blur, cv2.CV_32F, *o)).reshape(-1) for o in ((1, 0), (0, 1)))
        # textureless blobs: smooth noise made at a quarter of the size and brought up bilinearly (8 ms less)
        quarter = value_noise((max(1, H // 4), max(1, W // 4)), max(2, W // 80), rng)
        blobs = (cv2.resize(quarter, (W, H), interpolation=cv2.INTER_LINEAR) > 0.2).reshape(-1)
        noise, zf, out = self._noise(rng, H * W), z.reshape(-1), np.empty(H * W, np.uint16)

        def measured(d: np.ndarray, sl) -> np.ndarray:  # millimetres where the sensor returns depth d, else 0
            textureless = (gx[sl] + gy[sl] < S.hole_textureless) & blobs[sl]
            ok = (d > 0.2) & (d < S.max_range_m) & ~textureless & (zf[sl] > 0)
            return np.where(ok, np.rint(d * 1000), 0).astype(np.uint16)

        for _, sl in _strips(H, W):
            zs = zf[sl]
            out[sl] = measured(zs + noise[sl] * np.float32(S.depth_k) * zs * zs, sl)
        # flying pixels: across depth edges, a share of pixels take a depth between the two sides
        edge = np.flatnonzero((zmax - zmin > 0.3) & (zf > 0))
        fly = edge[rng.random(len(edge), dtype=np.float32) < S.flying_share]
        alpha = rng.random(len(fly), dtype=np.float32)
        out[fly] = measured(zmin[fly] + alpha * (zmax[fly] - zmin[fly]), fly)
        # holes where stereo matching fails on dark pixels
        dark = np.flatnonzero(lum.reshape(-1) < S.hole_dark)
        out[dark[rng.random(len(dark), dtype=np.float32) < 0.8]] = 0
        return out.reshape(H, W)


_BOX_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]])
_EDGES = (np.arange(6)[:, None, None] * 8 + _BOX_EDGES[None]).reshape(-1, 2)  # the 6 boxes of a vehicle's 48 vertices
_NEAR_M = 0.05


def _projected_boxes(V: np.ndarray, K: Intrinsics, T_wc: np.ndarray) -> np.ndarray:
    """(H*W,) bool: the pixels within the image rectangle of some vehicle (V, 48, 3): the rectangle round the
    projection of its boxes' part in front of the camera (their corners there, and where their edges cross the near
    plane), so any pixel whose ray meets a vehicle is in it."""
    c = ((V.reshape(-1, 3) - T_wc[:3, 3]) @ T_wc[:3, :3]).reshape(V.shape)  # camera frame
    a, b = c[:, _EDGES[:, 0]], c[:, _EDGES[:, 1]]  # (n, 72, 3) the boxes' edges
    za, zb = a[..., 2:3], b[..., 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        cross = a + (b - a) * ((_NEAR_M - za) / (zb - za))  # where the edge meets the near plane
    crosses = (za < _NEAR_M) != (zb < _NEAR_M)
    pts = np.concatenate([c, cross], 1)
    ok = np.concatenate([c[..., 2] >= _NEAR_M, crosses[..., 0]], 1)
    z = np.where(ok, pts[..., 2], 1.0)
    u = np.where(ok, pts[..., 0] / z * K.fx + K.cx, np.nan)
    v = np.where(ok, pts[..., 1] / z * K.fy + K.cy, np.nan)
    roi = np.zeros((K.height, K.width), bool)
    seen = ok.any(1)
    with np.errstate(invalid="ignore"):
        box = [
            np.nanmin(u[seen], 1) - 1,
            np.nanmax(u[seen], 1) + 2,
            np.nanmin(v[seen], 1) - 1,
            np.nanmax(v[seen], 1) + 2,
        ]
    lim = (K.width, K.width, K.height, K.height)
    edges = [np.clip(np.floor(x), 0, n).astype(int) for x, n in zip(box, lim, strict=True)]
    for u0, u1, v0, v1 in zip(*edges, strict=True):
        roi[v0:v1, u0:u1] = True
    return roi.reshape(-1)


@functools.lru_cache(maxsize=4)
def _rays_t(K: Intrinsics) -> np.ndarray:
    """(3, H*W) float32 camera rays (z = 1), as rows."""
    r = np.ascontiguousarray(camera_rays(K).T)
    r.flags.writeable = False
    return r

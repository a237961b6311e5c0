"""Light in the simulated garage: the lamp grid (cosine at the surface and at the downward lamp, inverse square, a
reach), an entrance zone of daylight, ambient light, and Blinn-Phong highlights.

Diffuse light does not depend on the view, so the static garage's is computed once per lot on coarse lightmaps (10 cm)
of the floor and of every wall segment when first seen, and looked up; the floor's is multiplied into its 1 cm albedo
once per 8 m tile (:func:`floor_atlas`), and the ceiling's lamp panels are drawn once into its own
(:func:`ceiling_atlas`). What moves (the vehicles) and what depends on the view (highlights) is lit
per frame by :meth:`Lamps.light`. A point is lit by the lamps within ``lamp_reach_m`` (horizontally) of the point.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from .materials import TEXEL_M, TILE_M, FloorAlbedo
from .scene import Lamp

__all__ = ["LightParams", "Lamps", "TileAtlas", "floor_atlas", "ceiling_atlas", "WallLightmap"]

_LIGHTMAP_M = 0.10  # lightmap texel of the floor and the walls
_CELL_M = 4.0  # lamps are bucketed by cells of this size: 14 candidates a point where 8 m cells give 20
_PANEL = (0.6, 0.12)  # half extent of a lamp's panel on the ceiling, metres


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


class Lamps:
    """The lamps (those on bucketed by cell for lighting), the ceiling's lamp panels, and the daylight of the
    entrance zone round ``entrance_xy``; lamps hang at height ``lz``."""

    def __init__(self, lamps: list[Lamp], light: LightParams, lz: float, entrance_xy: np.ndarray) -> None:
        self.params, self.lz = light, lz
        self.entrance_xy = np.asarray(entrance_xy, np.float32)
        self.all = np.array([(lamp.x, lamp.y, lamp.on) for lamp in lamps], np.float64).reshape(-1, 3)
        self.on = self.all[self.all[:, 2] > 0, :2].astype(np.float32)
        self._cells: dict[tuple[int, int], np.ndarray] = {}
        # the panels on a 1 m raster: a lamp's index in every cell its panel touches (lamps are metres apart)
        self.origin = np.floor(self.all[:, :2].min(0)) - 2 if len(self.all) else np.zeros(2)
        size = (np.ceil(self.all[:, :2].max(0) - self.origin) + 3).astype(int) if len(self.all) else np.ones(2, int)
        self.panel = np.full((int(size[0]), int(size[1])), -1, np.int32)
        for k, (x, y, _) in enumerate(self.all):
            for dx in (-_PANEL[0], _PANEL[0]):
                for dy in (-_PANEL[1], _PANEL[1]):
                    i, j = np.floor(np.array([x + dx, y + dy]) - self.origin).astype(int)
                    self.panel[i, j] = k
        self.panel_xy = np.r_[self.all[:, :2], [[1e9, 1e9]]].astype(np.float32)  # row -1: no lamp
        self.panel_on = np.r_[self.all[:, 2] > 0, False]

    def candidates(self, cell: tuple[int, int]) -> np.ndarray:
        """(L, 2) float32 the lamps on within reach of some point of ``cell`` (of ``_CELL_M``)."""
        c = self._cells.get(cell)
        if c is None:
            centre = (np.array(cell, np.float32) + 0.5) * _CELL_M
            near = np.linalg.norm(self.on - centre, axis=1) < self.params.lamp_reach_m + _CELL_M * 0.7072
            c = self._cells[cell] = self.on[near]
        return c

    def panels(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Which ceiling points (x, y) (M,) each are on a lamp's panel (M,) bool, and on a lit one (M,) bool."""
        i = np.clip((x - self.origin[0]).astype(np.int64), 0, self.panel.shape[0] - 1)
        j = np.clip((y - self.origin[1]).astype(np.int64), 0, self.panel.shape[1] - 1)
        k = np.take(self.panel, i * self.panel.shape[1] + j)
        on_panel = ((np.abs(x - np.take(self.panel_xy[:, 0], k)) < _PANEL[0])
                    & (np.abs(y - np.take(self.panel_xy[:, 1], k)) < _PANEL[1]))
        return on_panel, on_panel & np.take(self.panel_on, k)

    def daylight(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(M,) float32 the entrance zone's daylight at (x, y) (M,) each, plus the ambient light."""
        L = self.params
        dx, dy = x - self.entrance_xy[0], y - self.entrance_xy[1]
        day = np.exp(np.sqrt(dx * dx + dy * dy) * np.float32(-1 / L.entrance_radius_m))
        return np.float32(L.ambient) + np.float32((2.0 ** L.entrance_ev - 1.0) * 0.09) * day

    def light(self, P: np.ndarray, N: np.ndarray, eye: np.ndarray | None = None,
              diffuse: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Irradiance from the lamps at points ``P`` (M, 3) float32 with normals ``N`` (M, 3) (``diffuse``), and, seen
        from ``eye`` (3,), their Blinn-Phong highlights. Returns E (M,) and spec (M,) float32 (zeros where not
        asked)."""
        E, spec = np.zeros(len(P), np.float32), np.zeros(len(P), np.float32)
        if not len(P) or not len(self.on):
            return E, spec
        cell = np.floor(P[:, :2] * np.float32(1 / _CELL_M)).astype(np.int64)
        key = (cell[:, 0] + (1 << 20)) * (1 << 21) + cell[:, 1] + (1 << 20)
        order = np.argsort(key, kind="stable")
        cuts = np.r_[0, np.flatnonzero(np.diff(key[order])) + 1, len(order)]
        for a, b in zip(cuts[:-1], cuts[1:], strict=False):
            idx = order[a:b]
            lamps = self.candidates((int(cell[idx[0], 0]), int(cell[idx[0], 1])))
            if len(lamps):
                E[idx], spec[idx] = self._light(P[idx], N[idx], lamps, eye, diffuse)
        return E, spec

    def _light(self, P: np.ndarray, N: np.ndarray, lamps: np.ndarray, eye: np.ndarray | None, diffuse: bool) -> tuple:
        """:meth:`light` of points (m, 3) from lamps (L, 2), as (m, L) arrays."""
        L = self.params
        wx, wy = lamps[None, :, 0] - P[:, 0:1], lamps[None, :, 1] - P[:, 1:2]
        wz = np.float32(self.lz) - P[:, 2:3]
        r2 = wx * wx
        r2 += wy * wy
        inv = np.maximum(r2 + wz * wz, np.float32(0.25))
        np.sqrt(inv, out=inv)
        np.reciprocal(inv, out=inv)  # 1 / distance
        wx *= inv
        wy *= inv
        wzn = wz * inv
        # power x cos at the lamp (it shines down) / distance^2, within reach
        k = np.maximum(wzn, 0) * inv * inv * np.float32(L.lamp_power) * (r2 < np.float32(L.lamp_reach_m ** 2))
        E = (k * np.maximum(N[:, 0:1] * wx + N[:, 1:2] * wy + N[:, 2:3] * wzn, 0)).sum(1) if diffuse else 0.0
        if eye is None or not L.highlights:
            return E, 0.0
        v = eye.astype(np.float32)[None] - P
        v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-6)
        wx += v[:, 0:1]
        wy += v[:, 1:2]
        wzn += v[:, 2:3]  # the half vector, unnormalised
        c = N[:, 0:1] * wx + N[:, 1:2] * wy + N[:, 2:3] * wzn
        wx *= wx
        wy *= wy
        wzn *= wzn
        wx += wy
        wx += wzn
        np.sqrt(wx, out=wx)
        np.maximum(wx, np.float32(1e-6), out=wx)
        c /= wx
        np.clip(c, 0, 1, out=c)
        c16 = c * c
        c16 *= c16
        c16 *= c16
        c16 *= c16  # c^16
        c80 = c16 * c16
        c80 *= c80
        c80 *= c16  # c^80
        return E, 0.25 * (k * c80).sum(1)


class TileAtlas:
    """A surface's radiance and grey albedo per square tile of ``tile_m`` (over the scene's ``bounds``), ``texel_m``
    per texel, made by ``make(key, out)`` into ``out`` (n, n, 4) float32 (rows along +y) when first seen and kept in
    ``capacity`` slots of one array (least recently used slots are reused)."""

    def __init__(self, make, texel_m: float, tile_m: float, bounds: tuple[float, float, float, float],
                 capacity: int) -> None:
        self.make, self.texel, self.tile = make, texel_m, tile_m
        self.n = int(round(tile_m / texel_m))
        self.lo = np.floor(np.array(bounds[:2]) / tile_m).astype(np.int64) - 1
        self.span = np.floor(np.array(bounds[2:]) / tile_m).astype(np.int64) + 2 - self.lo
        self.capacity = capacity
        # linear R, G, B radiance and grey albedo (float32: gathering float16 cost 23 ms a frame at 1280 x 720)
        self.atlas = np.zeros((capacity, self.n, self.n, 4), np.float32)
        self.slots: OrderedDict[int, int] = OrderedDict()  # tile code -> slot
        self.made = 0

    def _slot(self, code: int, busy: set[int]) -> int:
        slot = self.slots.get(code)
        if slot is not None:
            self.slots.move_to_end(code)
            return slot
        if len(self.slots) < self.capacity:
            slot = len(self.slots)
        else:
            old = next(c for c, s in self.slots.items() if s not in busy)
            slot = self.slots.pop(old)
        self.slots[code] = slot
        self.make((int(self.lo[0] + code // self.span[1]), int(self.lo[1] + code % self.span[1])), self.atlas[slot])
        self.made += 1
        return slot

    def lookup(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(M, 4) float32 radiance and grey albedo at points (x, y) (M,) each, world metres."""
        # whole texels from the atlas's corner, then tile and texel within it by integer division
        gx = np.floor(x * np.float32(1 / self.texel)).astype(np.int64) - self.lo[0] * self.n
        gy = np.floor(y * np.float32(1 / self.texel)).astype(np.int64) - self.lo[1] * self.n
        np.clip(gx, 0, self.span[0] * self.n - 1, out=gx)
        np.clip(gy, 0, self.span[1] * self.n - 1, out=gy)
        ix, iy = gx // self.n, gy // self.n
        code = ix * self.span[1] + iy
        present = np.flatnonzero(np.bincount(code, minlength=int(self.span.prod())))
        texel = (gy - iy * self.n) * self.n + (gx - ix * self.n)
        out = np.empty((len(x), 4), np.float32)
        flat_atlas = self.atlas.reshape(-1, 4)
        for batch in range(0, len(present), self.capacity):  # more tiles in view than slots: a batch at a time
            codes = present[batch: batch + self.capacity]
            table = np.full(int(self.span.prod()), -1, np.int64)
            busy: set[int] = set()
            for c in codes:
                table[c] = s = self._slot(int(c), busy)
                busy.add(s)
            slot = np.take(table, code)
            sel = np.flatnonzero(slot >= 0) if len(present) > self.capacity else slice(None)
            out[sel] = np.take(flat_atlas, slot[sel] * (self.n * self.n) + texel[sel], axis=0)  # 3x faster than []
        return out


def floor_atlas(floor: FloorAlbedo, lamps: Lamps, bounds: tuple, capacity: int = 64) -> TileAtlas:
    """The floor's radiance under the lamps: its 1 cm albedo (8 m tiles) times its 10 cm lightmap."""
    n, m = int(round(TILE_M / TEXEL_M)), int(round(TILE_M / _LIGHTMAP_M)) + 1
    # bilinear weights from the lightmap's nodes (every 10 cm, both edges) to the albedo's texel centres
    f = (np.arange(n) + 0.5) * TEXEL_M / _LIGHTMAP_M
    lo = np.minimum(np.floor(f).astype(int), m - 2)
    up = np.zeros((n, m), np.float32)
    up[np.arange(n), lo] = 1 - (f - lo)
    up[np.arange(n), lo + 1] = f - lo
    nodes = np.arange(m, dtype=np.float32) * _LIGHTMAP_M

    def make(key: tuple[int, int], out: np.ndarray) -> None:
        X, Y = np.meshgrid(key[0] * TILE_M + nodes, key[1] * TILE_M + nodes)  # rows along +y, as the albedo's
        P = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1).astype(np.float32)
        N = np.broadcast_to(np.array([0, 0, 1], np.float32), P.shape)
        E = lamps.light(P, N)[0] + lamps.daylight(P[:, 0], P[:, 1])
        E = up @ E.reshape(X.shape) @ up.T
        albedo = floor.make(key)
        np.multiply(albedo, E[..., None], out=out[..., :3])
        out[..., 3] = albedo @ np.full(3, 1 / 3, np.float32)

    return TileAtlas(make, TEXEL_M, TILE_M, bounds, capacity)


def ceiling_atlas(lamps: Lamps, bounds: tuple, texel_m: float = 0.02, capacity: int = 64) -> TileAtlas:
    """The ceiling's radiance at 2 cm: grey paint and the lamps' panels (lit ones glow), under the daylight only (the
    lamps shine downwards)."""
    n = int(round(TILE_M / texel_m))
    centres = (np.arange(n, dtype=np.float32) + 0.5) * texel_m

    def make(key: tuple[int, int], out: np.ndarray) -> None:
        X, Y = np.meshgrid(key[0] * TILE_M + centres, key[1] * TILE_M + centres)
        x, y = X.ravel(), Y.ravel()
        panel, lit = lamps.panels(x, y)
        albedo = np.where(panel[:, None], np.float32(0.85), np.array([0.50, 0.50, 0.49], np.float32))
        rad = albedo * lamps.daylight(x, y)[:, None] + np.where(lit, np.float32(6.0), np.float32(0))[:, None]
        out[..., :3] = rad.reshape(n, n, 3)
        out[..., 3] = albedo.mean(1).reshape(n, n)

    return TileAtlas(make, texel_m, TILE_M, bounds, capacity)


class WallLightmap:
    """Irradiance on every wall segment's free side on a 5 cm grid along it and up it, made when first seen, read at
    the nearest node (the light changes by well under a code value over 2.5 cm; one gather instead of four)."""

    def __init__(self, segments: np.ndarray, height: float, lamps: Lamps, texel_m: float = 0.05) -> None:
        self.lamps, self.texel = lamps, texel_m
        self.a = segments[:, 0].astype(np.float32)
        d = (segments[:, 1] - segments[:, 0]).astype(np.float32)
        length = np.linalg.norm(d, axis=1)
        self.e = d / np.maximum(length, 1e-9)[:, None]
        self.normal = np.stack([-self.e[:, 1], self.e[:, 0], np.zeros(len(d), np.float32)], 1)  # the free side
        self.rows = int(round(height / texel_m)) + 1
        self.cols = np.floor(length / texel_m).astype(np.int64) + 2
        self.start = np.r_[0, np.cumsum(self.cols)[:-1]] * self.rows
        self.E = np.zeros(int(self.cols.sum()) * self.rows, np.float32)
        self.ready = np.zeros(len(segments), bool)

    def _make(self, segs: np.ndarray) -> None:
        cols = self.cols[segs]
        seg = np.repeat(segs, cols * self.rows)
        local = np.concatenate([np.arange(c * self.rows) for c in cols])
        s = (local // self.rows).astype(np.float32) * self.texel
        z = (local % self.rows).astype(np.float32) * self.texel
        xy = self.a[seg] + self.e[seg] * s[:, None]
        P = np.column_stack([xy, z]).astype(np.float32)
        self.E[self.start[seg] + local] = self.lamps.light(P, self.normal[seg])[0] + self.lamps.daylight(
            xy[:, 0], xy[:, 1]
        )
        self.ready[segs] = True

    def lookup(self, seg: np.ndarray, s: np.ndarray, z: np.ndarray) -> np.ndarray:
        """(M,) float32 irradiance at ``s`` (M,) metres along segment ``seg`` (M,), ``z`` (M,) metres up."""
        missing = np.unique(seg[~np.take(self.ready, seg)])
        if len(missing):
            self._make(missing)
        c = np.clip(np.rint(s * np.float32(1 / self.texel)).astype(np.int64), 0, np.take(self.cols, seg) - 1)
        r = np.clip(np.rint(z * np.float32(1 / self.texel)).astype(np.int64), 0, self.rows - 1)
        return np.take(self.E, np.take(self.start, seg) + c * self.rows + r)

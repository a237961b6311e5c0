"""Procedural materials fixed by the seed: concrete floor with stains and fine noise at 1 cm per texel, painted
space outlines, lane arrows and space numbers; walls with paint bands, columns with hazard bands, "B1" signs and lift
icons. Albedo is linear RGB in [0, 1]."""

from __future__ import annotations

from collections import OrderedDict

import cv2
import numpy as np
import shapely

from ..geometry.paint import SYMBOL_MAX_M2
from ..osm.floorplan import FloorPlan

__all__ = ["FloorAlbedo", "WallAlbedo", "value_noise", "TILE_M", "TEXEL_M"]

TILE_M = 8.0  # the floor albedo is made per tile of this size
TEXEL_M = 0.01
_TILE_M, _TEXEL_M = TILE_M, TEXEL_M


def value_noise(shape: tuple[int, int], cell: float, rng: np.random.Generator) -> np.ndarray:
    """(H, W) smooth noise in [-1, 1] with features of ``cell`` pixels (bicubic upsampling of a random grid)."""
    gh, gw = int(np.ceil(shape[0] / cell)) + 3, int(np.ceil(shape[1] / cell)) + 3
    grid = rng.uniform(-1, 1, (gh, gw)).astype(np.float32)
    if gh * gw * cell * cell <= 4 * shape[0] * shape[1]:
        up = cv2.resize(grid, (int(gw * cell), int(gh * cell)), interpolation=cv2.INTER_CUBIC)
        return np.clip(up[int(cell): int(cell) + shape[0], int(cell): int(cell) + shape[1]], -1, 1)
    # coarse noise: only the window is interpolated (the same map as resize's, within 1e-6; 2x faster at 300 px)
    off = (int(cell) + 0.5) / cell - 0.5
    M = np.array([[1 / cell, 0, off], [0, 1 / cell, off]], np.float64)
    up = cv2.warpAffine(grid, M, (shape[1], shape[0]), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                        borderMode=cv2.BORDER_REPLICATE)
    return np.clip(up, -1, 1)


class FloorAlbedo:
    """Floor albedo at 1 cm, generated per 8 m tile on demand and kept in a small LRU."""

    def __init__(self, plan: FloorPlan, seed: int, line_width_m: float = 0.13, yellow_lines: bool = False,
                 cache_tiles: int = 48) -> None:
        self.plan, self.seed, self.cache_tiles = plan, seed, cache_tiles
        self.line_px = max(1, int(round(line_width_m / _TEXEL_M)))
        self.line_rgb = (0.78, 0.62, 0.08) if yellow_lines else (0.82, 0.82, 0.78)
        self.tiles: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        self.spaces = [s.polygon for s in plan.spaces]
        self.names = [s.name for s in plan.spaces]
        self.tree = shapely.STRtree(self.spaces) if self.spaces else None
        self.marks = [m.geometry for m in plan.markings if m.geometry.geom_type.endswith("Polygon")]
        self.mark_filled = [g.area <= SYMBOL_MAX_M2 for g in self.marks]  # as the map prior paints them
        self.mark_tree = shapely.STRtree(self.marks) if self.marks else None
        self.arrows = self._lane_arrows()

    def _lane_arrows(self) -> list:
        """Arrow polygons every 15 m along lanes, pointing along the lane."""
        out = []
        for lane in self.plan.lanes:
            for s in np.arange(5.0, lane.length - 2.0, 15.0):
                p, q = np.asarray(lane.interpolate(s).coords[0]), np.asarray(lane.interpolate(s + 1.0).coords[0])
                d = (q - p) / max(np.linalg.norm(q - p), 1e-9)
                n = np.array([-d[1], d[0]])
                shape = [(-1.2, -0.15), (0.3, -0.15), (0.3, -0.45), (1.2, 0.0), (0.3, 0.45), (0.3, 0.15), (-1.2, 0.15)]
                out.append(shapely.Polygon([tuple(p + a * d + b * n) for a, b in shape]))
        return out

    def make(self, key: tuple[int, int]) -> np.ndarray:
        """(n, n, 3) float32 linear albedo of the 8 m tile ``key`` at 1 cm; row r runs along +y (y = (r + 0.5) cm)."""
        n = int(_TILE_M / _TEXEL_M)
        rng = np.random.default_rng([self.seed, key[0] + 10_000, key[1] + 10_000])
        fine = value_noise((n, n), 3, rng)
        mid = value_noise((n, n), 40, rng)
        coarse = value_noise((n, n), 300, rng)
        stains = np.clip(value_noise((n, n), 90, rng) - 0.55, 0, 1) * 1.6
        base = 0.36 + 0.035 * fine + 0.04 * mid + 0.06 * coarse - 0.12 * stains
        img = base[:, :, None] * np.array([1.0, 0.99, 0.96], np.float32)
        x0, y0 = key[0] * _TILE_M, key[1] * _TILE_M
        window = shapely.box(x0 - 1, y0 - 1, x0 + _TILE_M + 1, y0 + _TILE_M + 1)

        def px(coords: np.ndarray) -> np.ndarray:
            p = (np.asarray(coords)[:, :2] - (x0, y0)) / _TEXEL_M - 0.5
            return np.round(p * 16).astype(np.int32)

        paint = np.zeros((n, n), np.uint8)
        if self.tree is not None:
            for k in self.tree.query(window):
                cv2.polylines(paint, [px(self.spaces[k].exterior.coords)], True, 1, self.line_px, cv2.LINE_AA, 4)
        if self.mark_tree is not None:
            for k in self.mark_tree.query(window):
                for poly in getattr(self.marks[k], "geoms", [self.marks[k]]):
                    if self.mark_filled[k]:
                        cv2.fillPoly(paint, [px(poly.exterior.coords)], 1, cv2.LINE_AA, 4)
                    else:
                        cv2.polylines(paint, [px(poly.exterior.coords)], True, 1, self.line_px, cv2.LINE_AA, 4)
        for a in self.arrows:
            if a.intersects(window):
                cv2.fillPoly(paint, [px(a.exterior.coords)], 1, cv2.LINE_AA, 4)
        # worn paint: a little noise on the mask
        wear = value_noise((n, n), 6, rng) > -0.75
        painted = np.flatnonzero(paint.reshape(-1) & wear.reshape(-1))  # the paint mask is 0 or 1: only there
        flat = img.reshape(-1, 3)
        flat[painted] = np.array(self.line_rgb, np.float32) * (0.92 + 0.08 * fine.reshape(-1)[painted, None])
        # space numbers at the open end of each space
        if self.tree is not None:
            text = np.zeros((n, n), np.uint8)
            for k in self.tree.query(window):
                name = self.names[k]
                if not name:
                    continue
                c = np.asarray(self.spaces[k].centroid.coords[0])
                p = px(c[None])[0] // 16
                cv2.putText(
                    text, name[-3:], (int(p[0]) - 40, int(p[1]) + 14), cv2.FONT_HERSHEY_SIMPLEX, 1.2, 1, 6, cv2.LINE_AA
                )
            flat[np.flatnonzero(text.reshape(-1))] = np.array(self.line_rgb, np.float32)
        return np.clip(img, 0, 1, out=img)

    def tile(self, key: tuple[int, int]) -> np.ndarray:
        t = self.tiles.get(key)
        if t is None:
            t = self.make(key)
            self.tiles[key] = t
            while len(self.tiles) > self.cache_tiles:
                self.tiles.popitem(last=False)
        else:
            self.tiles.move_to_end(key)
        return t

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) world metres -> (N, 3) linear albedo (rows of the texture run along +y)."""
        ij = np.floor(xy / _TILE_M).astype(np.int64)
        flat = (ij[:, 0] + 100_000) * 1_000_000 + (ij[:, 1] + 100_000)  # one int per tile: a 1-D unique is fast
        out = np.empty((len(xy), 3), np.float32)
        n = int(_TILE_M / _TEXEL_M)
        for key in np.unique(flat):
            sel = flat == key
            i, j = int(key // 1_000_000 - 100_000), int(key % 1_000_000 - 100_000)
            c = np.clip(((xy[sel] - (i * _TILE_M, j * _TILE_M)) / _TEXEL_M).astype(np.int64), 0, n - 1)
            out[sel] = self.tile((i, j))[c[:, 1], c[:, 0]]
        return out


def _sign(text: str, rgb_bg: tuple, size: int = 64) -> np.ndarray:
    img = np.zeros((size, size, 3), np.uint8)
    img[:] = np.round(np.array(rgb_bg) * 255).astype(np.uint8)
    cv2.putText(img, text, (6, 46), cv2.FONT_HERSHEY_DUPLEX, 1.35, (230, 230, 230), 3, cv2.LINE_AA)
    return img.astype(np.float32) / 255.0


def _lift_icon(size: int = 64) -> np.ndarray:
    img = np.zeros((size, size, 3), np.uint8)
    img[:] = (13, 64, 31)
    white = (230, 230, 230)
    cv2.rectangle(img, (14, 10), (50, 54), white, 3)
    cv2.fillPoly(img, [np.array([[32, 16], [24, 28], [40, 28]])], white)
    cv2.fillPoly(img, [np.array([[32, 48], [24, 36], [40, 36]])], white)
    return img.astype(np.float32) / 255.0


_SIGN_B1 = _sign("B1", (0.04, 0.12, 0.42))
_SIGN_LIFT = _lift_icon()


class WallAlbedo:
    """Linear albedo of wall and column hits: paint bands, a skirting, columns' hazard stripes, "B1" and lift signs;
    the per-segment constants (direction, length, grain phase) are computed once for the scene's segments."""

    def __init__(self, segments: np.ndarray, seed: int, band_rgb: tuple = (0.10, 0.32, 0.18)) -> None:
        d = (segments[:, 1] - segments[:, 0]).astype(np.float32)
        self.length = np.linalg.norm(d, axis=1).astype(np.float32)
        e = (d / np.maximum(self.length, 1e-9)[:, None]).astype(np.float32)
        self.ax, self.ay = (np.ascontiguousarray(segments[:, 0, j], np.float32) for j in range(2))
        self.ex, self.ey = np.ascontiguousarray(e[:, 0]), np.ascontiguousarray(e[:, 1])
        self.phase = np.random.default_rng(seed).uniform(0, 100, len(segments)).astype(np.float32)
        self.band_rgb = np.array(band_rgb, np.float32)

    def along(self, x: np.ndarray, y: np.ndarray, seg: np.ndarray) -> np.ndarray:
        """(N,) metres along the segment ``seg`` (N,) of the points (x, y) (N,) each."""
        return (x - np.take(self.ax, seg)) * np.take(self.ex, seg) + (y - np.take(self.ay, seg)) * np.take(self.ey, seg)

    def __call__(self, s: np.ndarray, z: np.ndarray, seg: np.ndarray, is_column: np.ndarray) -> np.ndarray:
        """(N, 3) float32 albedo at ``s`` (N,) metres along segment ``seg`` (N,), height ``z`` (N,); columns (N,)
        bool."""
        length = np.take(self.length, seg)
        grain = 0.03 * np.sin(s * 37.0 + z * 23.0 + np.take(self.phase, seg)) * np.sin(s * 11.0 - z * 7.0)
        out = (0.62 + grain)[:, None] * np.array([1.0, 0.99, 0.95], np.float32)
        out[z < 0.12] = (0.22, 0.22, 0.22)  # skirting
        out[(~is_column) & (z > 1.0) & (z < 1.25)] = self.band_rgb
        # columns: yellow and black hazard stripes up to 1 m, a green band above
        stripe = (((s + z) / 0.25).astype(np.int64) % 2) == 0
        hz = is_column & (z < 1.0)
        out[hz & stripe] = (0.75, 0.6, 0.05)
        out[hz & ~stripe] = (0.04, 0.04, 0.04)
        out[is_column & (z >= 1.0) & (z < 1.3)] = self.band_rgb
        # signs: "B1" in the middle of long walls, a lift icon on every third (a -> b runs right to left, seen from
        # the free side, so the sign's columns run from b to a)
        sign = np.flatnonzero((~is_column) & (length > 5.0) & (np.abs(s - length / 2) < 0.4) & (z > 1.6) & (z < 2.4))
        if len(sign):
            u = np.clip(((length[sign] / 2 + 0.4 - s[sign]) / 0.8 * 63).astype(int), 0, 63)
            v = np.clip(((2.4 - z[sign]) / 0.8 * 63).astype(int), 0, 63)
            out[sign] = np.where((seg[sign] % 3 == 0)[:, None], _SIGN_LIFT[v, u], _SIGN_B1[v, u])
        return out

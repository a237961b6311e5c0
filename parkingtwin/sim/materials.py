"""Procedural materials fixed by the seed: concrete floor with stains and fine noise at 1 cm per texel, painted
space outlines, lane arrows and space numbers; walls with paint bands, columns with hazard bands, "B1" signs and lift
icons. Albedo is linear RGB in [0, 1]."""

from __future__ import annotations

from collections import OrderedDict

import cv2
import numpy as np
import shapely

from ..osm.floorplan import FloorPlan

__all__ = ["FloorAlbedo", "wall_albedo", "value_noise"]

_TILE_M = 8.0
_TEXEL_M = 0.01


def value_noise(shape: tuple[int, int], cell: float, rng: np.random.Generator) -> np.ndarray:
    """(H, W) smooth noise in [-1, 1] with features of ``cell`` pixels (bicubic upsampling of a random grid)."""
    gh, gw = int(np.ceil(shape[0] / cell)) + 3, int(np.ceil(shape[1] / cell)) + 3
    grid = rng.uniform(-1, 1, (gh, gw)).astype(np.float32)
    up = cv2.resize(grid, (int(gw * cell), int(gh * cell)), interpolation=cv2.INTER_CUBIC)
    return np.clip(up[int(cell): int(cell) + shape[0], int(cell): int(cell) + shape[1]], -1, 1)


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

    def _make(self, key: tuple[int, int]) -> np.ndarray:
        n = int(_TILE_M / _TEXEL_M)
        rng = np.random.default_rng([self.seed, key[0] + 10_000, key[1] + 10_000])
        fine = value_noise((n, n), 3, rng)
        mid = value_noise((n, n), 40, rng)
        coarse = value_noise((n, n), 300, rng)
        stains = np.clip(value_noise((n, n), 90, rng) - 0.55, 0, 1) * 1.6
        base = 0.36 + 0.035 * fine + 0.04 * mid + 0.06 * coarse - 0.12 * stains
        img = np.repeat(base[:, :, None], 3, 2) * np.array([1.0, 0.99, 0.96], np.float32)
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
                    cv2.fillPoly(paint, [px(poly.exterior.coords)], 1, cv2.LINE_AA, 4)
        for a in self.arrows:
            if a.intersects(window):
                cv2.fillPoly(paint, [px(a.exterior.coords)], 1, cv2.LINE_AA, 4)
        # worn paint: a little noise on the mask
        wear = (value_noise((n, n), 6, rng) > -0.75).astype(np.float32)
        m = paint.astype(np.float32) * wear
        img = img * (1 - m[:, :, None]) + m[:, :, None] * np.array(self.line_rgb, np.float32) * (0.92 + 0.08 * fine[:, :, None])
        # space numbers at the open end of each space
        if self.tree is not None:
            text = np.zeros((n, n), np.uint8)
            for k in self.tree.query(window):
                name = self.names[k]
                if not name:
                    continue
                c = np.asarray(self.spaces[k].centroid.coords[0])
                p = px(c[None])[0] // 16
                cv2.putText(text, name[-3:], (int(p[0]) - 40, int(p[1]) + 14), cv2.FONT_HERSHEY_SIMPLEX, 1.2, 1, 6, cv2.LINE_AA)
            t = text.astype(np.float32)[:, :, None]
            img = img * (1 - t) + t * np.array(self.line_rgb, np.float32)
        return np.clip(img, 0, 1).astype(np.float32)

    def tile(self, key: tuple[int, int]) -> np.ndarray:
        t = self.tiles.get(key)
        if t is None:
            t = self._make(key)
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


def wall_albedo(xy: np.ndarray, z: np.ndarray, seg: np.ndarray, segments: np.ndarray, is_column: np.ndarray,
                seed: int, band_rgb: tuple = (0.10, 0.32, 0.18)) -> np.ndarray:
    """(N, 3) linear albedo of wall and column hits.

    Args:
        xy: (N, 2), z: (N,) hit points; seg: (N,) wall segment index; segments: (S, 2, 2); is_column: (N,) bool.
    """
    a, b = segments[seg, 0], segments[seg, 1]
    length = np.linalg.norm(b - a, axis=1)
    s = ((xy - a) * (b - a)).sum(1) / np.maximum(length, 1e-9)
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 100, len(segments))
    grain = 0.03 * np.sin(s * 37.0 + z * 23.0 + phase[seg]) * np.sin(s * 11.0 - z * 7.0)
    out = np.repeat((0.62 + grain)[:, None], 3, 1) * np.array([1.0, 0.99, 0.95])
    skirt = z < 0.12
    out[skirt] = (0.22, 0.22, 0.22)
    band = (~is_column) & (z > 1.0) & (z < 1.25)
    out[band] = band_rgb
    # columns: yellow and black hazard stripes up to 1 m, a green band above
    stripe = (((s + z) / 0.25).astype(np.int64) % 2) == 0
    hz = is_column & (z < 1.0)
    out[hz & stripe] = (0.75, 0.6, 0.05)
    out[hz & ~stripe] = (0.04, 0.04, 0.04)
    out[is_column & (z >= 1.0) & (z < 1.3)] = band_rgb
    # signs: "B1" in the middle of long walls, a lift icon on walls of the lift core (short segments near 4 m)
    long_wall = (~is_column) & (length > 5.0)
    sign_mask = long_wall & (np.abs(s - length / 2) < 0.4) & (z > 1.6) & (z < 2.4)
    if sign_mask.any():
        # seen from the free side, a -> b runs from right to left: the sign's columns run from b to a
        u = np.clip(((length[sign_mask] / 2 + 0.4 - s[sign_mask]) / 0.8 * 63).astype(int), 0, 63)
        v = np.clip(((2.4 - z[sign_mask]) / 0.8 * 63).astype(int), 0, 63)
        icon = np.where((seg[sign_mask] % 3 == 0)[:, None], _SIGN_LIFT[v, u], _SIGN_B1[v, u])
        out[sign_mask] = icon
    return out.astype(np.float32)

"""M_geo: the map's signed 2D distance field, its extruded TSDF, and the field's zero level set as polygons.

Sign convention: positive in free space, negative inside structure, metres. The 3D TSDF is the 2D field extruded
along z over the storey, ``tsdf(x, y, z) = clip(phi_2d(x, y), -tau, tau)`` for ``0 <= z <= H``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import shapely
from shapely.geometry import MultiPolygon
from shapely.geometry.base import BaseGeometry
from skimage import measure

from ..shapes import polygon_parts

__all__ = ["Raster", "raster_for", "rasterize", "signed_distance_2d", "truncate", "tsdf_3d", "zero_level_polygons"]

_SHIFT = 8  # fixed-point bits for cv2.fillPoly: 1/256 pixel


@dataclass(frozen=True)
class Raster:
    """A regular 2D grid in world metres; pixel ``[r, c]`` has its centre at ``(x0 + (c+0.5) v, y0 + (r+0.5) v)``."""

    x0: float
    y0: float
    voxel: float
    nx: int
    ny: int

    def to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) world metres -> (N, 2) fractional (col, row), pixel centres at integers."""
        return (xy - (self.x0, self.y0)) / self.voxel - 0.5

    def to_world(self, colrow: np.ndarray) -> np.ndarray:
        return (colrow + 0.5) * self.voxel + (self.x0, self.y0)


def raster_for(bounds: tuple[float, float, float, float], voxel: float, pad: float) -> Raster:
    """A raster covering ``bounds`` plus ``pad``, with its corner on a multiple of ``voxel`` (tile edges fall on pixel
    edges)."""
    x0 = np.floor((bounds[0] - pad) / voxel) * voxel
    y0 = np.floor((bounds[1] - pad) / voxel) * voxel
    nx = int(np.ceil((bounds[2] + pad - x0) / voxel))
    ny = int(np.ceil((bounds[3] + pad - y0) / voxel))
    return Raster(float(x0), float(y0), voxel, nx, ny)


def _rings(geom: BaseGeometry, raster: Raster) -> tuple[list[np.ndarray], list[np.ndarray]]:
    polys = polygon_parts(geom)
    def to_px(ring) -> np.ndarray:
        return np.round(raster.to_pixel(np.asarray(ring.coords)[:, :2]) * (1 << _SHIFT)).astype(np.int32)

    ext = [to_px(p.exterior) for p in polys]
    holes = [to_px(r) for p in polys for r in p.interiors]
    return ext, holes


def rasterize(geom: BaseGeometry, raster: Raster) -> np.ndarray:
    """(ny, nx) bool: pixels whose centre lies inside the polygon(s) ``geom`` (holes respected).

    ``cv2.fillPoly`` (one call, even-odd rule, so holes and islands in holes come out right) also fills every pixel
    an edge touches, which would bias free space outwards by up to half a pixel; the pixels along the rings are
    therefore decided exactly, by a point-in-polygon test of their centres.
    """
    mask = np.zeros((raster.ny, raster.nx), np.uint8)
    ext, holes = _rings(geom, raster)
    if not ext:
        return mask.astype(bool)
    cv2.fillPoly(mask, ext + holes, 1, lineType=cv2.LINE_8, shift=_SHIFT)
    edge = np.zeros_like(mask)
    cv2.polylines(edge, ext + holes, True, 1, thickness=1, lineType=cv2.LINE_8, shift=_SHIFT)
    cr = cv2.findNonZero(cv2.dilate(edge, np.ones((3, 3), np.uint8)))  # col, row; far faster than np.nonzero
    if cr is None:
        return mask.astype(bool)
    cr = cr.reshape(-1, 2)
    cols, rows = cr[:, 0], cr[:, 1]
    centres = raster.to_world(cr.astype(np.float64))
    shapely.prepare(geom)
    mask[rows, cols] = shapely.contains_xy(geom, centres[:, 0], centres[:, 1])
    return mask.astype(bool)


def signed_distance_2d(free: np.ndarray, voxel: float) -> np.ndarray:
    """Signed Euclidean distance to the free/solid boundary (pixel edges), + in free space, metres.

    Args:
        free: (H, W) bool, True in free space.

    Returns:
        (H, W) float32 metres.

    OpenCV's exact Euclidean transform (DIST_MASK_PRECISE) is used instead of scipy's ``distance_transform_edt``:
    on a 2650 x 2530 raster it took 0.13 s against 1.04 s, with results equal within 1e-6 pixel.
    """
    f = free.astype(np.uint8)
    d_free = cv2.distanceTransform(f, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    d_solid = cv2.distanceTransform(1 - f, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    # a pixel centre is half a pixel from the boundary edge next to it
    return (np.where(free, d_free - 0.5, -(d_solid - 0.5)) * voxel).astype(np.float32)


def truncate(phi: np.ndarray, tau: float) -> np.ndarray:
    """The TSDF: ``phi`` clipped to [-tau, tau]."""
    return np.clip(phi, -tau, tau)


def tsdf_3d(tsdf_2d: np.ndarray, z: np.ndarray, height: float, tau: float) -> np.ndarray:
    """The extruded 3D TSDF on a stack of heights.

    Args:
        tsdf_2d: (H, W) float32 metres. z: (D,) heights in metres.

    Returns:
        (D, H, W): the 2D field inside the storey; below the floor and above ``height``, the distance to those planes
        (negative: the slab and the ceiling are outside the free volume), truncated at ``tau``.
    """
    zz = np.asarray(z, np.float32)[:, None, None]
    return np.clip(np.minimum(np.minimum(tsdf_2d[None], zz), height - zz), -tau, tau)


def zero_level_polygons(phi: np.ndarray, raster: Raster, simplify: float) -> MultiPolygon:
    """Free space bounded by the zero level set of ``phi`` (marching squares), simplified by ``simplify`` metres.

    The raster's border must be solid (pad it), so that every contour is closed.
    """
    rings = [c for c in measure.find_contours(phi, 0.0) if len(c) >= 4]
    lines = [shapely.LineString(raster.to_world(c[:, ::-1])) for c in rings]
    faces = list(shapely.polygonize(lines).geoms)
    if not faces:
        return MultiPolygon()
    probe = shapely.get_coordinates(shapely.point_on_surface(np.asarray(faces, dtype=object)))
    cr = np.round(raster.to_pixel(probe)).astype(int)
    cr = np.clip(cr, 0, (raster.nx - 1, raster.ny - 1))
    free = [f for f, keep in zip(faces, phi[cr[:, 1], cr[:, 0]] > 0, strict=False) if keep]
    merged = shapely.unary_union(free).simplify(simplify, preserve_topology=True)
    return MultiPolygon([shapely.geometry.polygon.orient(p) for p in polygon_parts(merged) if p.area > 0])

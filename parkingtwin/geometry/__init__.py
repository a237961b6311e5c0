"""M_geo: the static twin from the map. TSDF, zero-level mesh cut into tiles, surface samples."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np
import shapely
from shapely.geometry import MultiPolygon
from tqdm import tqdm

from ..osm.floorplan import FloorPlan
from ..params import GeometryParams
from ..shapes import as_multipolygon
from .mesh import Surface, TileMesh, border_nodes, merge_meshes, tile_mesh
from .samples import SampleKind, TileSamples, tile_samples
from .sdf import Raster, raster_for, rasterize, signed_distance_2d, truncate, zero_level_polygons

__all__ = ["SampleKind", "StaticTwin", "Surface", "TileMesh", "TileSamples", "build_static_twin", "merge_meshes"]

_PRECISION = 1e-4  # metres: the grid all mesh vertices are snapped to, so tiles compute identical cut points


@dataclass
class StaticTwin:
    """The map's static twin: TSDF raster, zero-level free floor, and per tile its mesh and sample layout.

    tsdf: (ny, nx) float32 metres on ``raster`` (positive in free space), truncated at tau; extruded along z.
    """

    plan: FloorPlan
    params: GeometryParams
    tile_size_m: float
    raster: Raster
    tsdf: np.ndarray
    free: MultiPolygon
    meshes: dict[tuple[int, int], TileMesh]
    samples: dict[tuple[int, int], TileSamples]

    def mesh(self) -> TileMesh:
        """All tiles' meshes in one (vertices not welded across tiles)."""
        return merge_meshes([self.meshes[k] for k in sorted(self.meshes)])


def build_static_twin(plan: FloorPlan, params: GeometryParams, tiles: Iterable[tuple[int, int]], tile_size_m: float,
                      progress: bool = False) -> StaticTwin:
    """Rasterise the free floor, take the signed 2D EDT, truncate it, mesh its zero level per tile, lay out samples.

    Args:
        tiles: tile indices (i, j) to build; tile (i, j) covers [i S, (i+1) S) x [j S, (j+1) S) in world metres.
    """
    pad = params.tau_m + 2 * params.voxel_m
    raster = raster_for(plan.site.bounds, params.voxel_m, pad)
    phi = signed_distance_2d(rasterize(plan.free, raster), params.voxel_m)
    tsdf = truncate(phi, params.tau_m)
    free = shapely.set_precision(zero_level_polygons(tsdf, raster, params.simplify_m), _PRECISION)
    site = shapely.set_precision(plan.site, _PRECISION)
    free = as_multipolygon(free.intersection(site))
    shapely.prepare(free)
    shapely.prepare(site)
    vertices = np.unique(np.concatenate([shapely.get_coordinates(free), shapely.get_coordinates(site)]), axis=0)
    meshes, samples = {}, {}
    S = tile_size_m
    for i, j in tqdm(list(tiles), desc="tiles", unit="tile", disable=not progress, leave=False):
        bounds = (i * S, j * S, (i + 1) * S, (j + 1) * S)
        m = tile_mesh(free, site, bounds, params.storey_height_m, params.slab_m, border_nodes(vertices, bounds),
                      params.ceiling)
        if not len(m.faces):
            continue
        meshes[(i, j)] = m
        free_t = as_multipolygon(free.intersection(shapely.box(*bounds)))
        samples[(i, j)] = tile_samples(free_t, m.walls, bounds[:2], S, params.floor_texel_m, params.wall_texel_m,
                                       params.storey_height_m, params.ceiling_texel_m if params.ceiling else None)
    return StaticTwin(plan, params, S, raster, tsdf, free, meshes, samples)

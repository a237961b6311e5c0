"""Jobs on the store: build the static twin of a map into a store, export a store for engines, draw a preview."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import shapely
import trimesh
from tqdm import tqdm

from parkingtwin.fusion import ColourMode
from parkingtwin.geometry import Surface, TileMesh, build_static_twin, merge_meshes
from parkingtwin.geometry.paint import plan_texture
from parkingtwin.osm import FloorPlan, read_floorplan
from parkingtwin.osm.align import dominant_angle, edge_segments
from parkingtwin.params import Params

from .export import scene_glb, tile_scene, write_glb
from .glb_bytes import glb_stamp
from .grid import TileGrid, tile_key
from .store import TileStore

__all__ = [
    "assemble",
    "bake_store",
    "bake_one",
    "build_geometry",
    "draw_preview",
    "export_store",
    "mesh_quality",
    "prior_tile_glb",
]


def build_geometry(
    map_path: str | Path, out: str | Path, params: Params, progress: bool = False
) -> tuple[TileStore, dict, FloorPlan]:
    """Read a map, build its static twin over the tile grid, write the store. Returns the store, a summary, the plan."""
    t0 = time.perf_counter()
    plan = read_floorplan(map_path, params.map)
    grid = TileGrid.covering(plan.site.bounds, params.tiles.size_m)
    twin = build_static_twin(plan, params.geometry, grid.all(), grid.size_m, progress=progress)
    store = TileStore.create(out, twin, params, grid)
    seconds = time.perf_counter() - t0
    mesh = twin.mesh()
    aligned = [g for g in plan.solid.geoms] + [s.polygon for s in plan.spaces]
    residual = dominant_angle(edge_segments(aligned)) if aligned else 0.0
    residual = min(residual, 90.0 - residual)
    b = plan.site.bounds
    s = plan.summary()
    summary = {
        **{k: s[k] for k in ("parking_spaces", "floor_area_m2", "slot_width_median_m", "profile", "level")},
        "tiles": len(twin.meshes), "vertices": len(mesh.vertices), "faces": len(mesh.faces),
        "seconds": round(seconds, 3),
        "levels": s["levels"], "units": s["units"], "metres_per_unit": s["metres_per_unit"],
        "extent_m": s["extent_m"], "bbox_area_m2": round((b[2] - b[0]) * (b[3] - b[1]), 1),
        # the plan's free floor, as `store info` reports it; the mesh's (its zero level set, voxel-rounded) beside
        "free_area_m2": s["free_area_m2"], "mesh_free_area_m2": round(twin.free.area, 1), "theta_deg": s["theta_deg"],
        "dominant_angle_residual_deg": round(residual, 4),
        "vertices_per_m2": round(len(mesh.vertices) / max(plan.floor.area, 1e-9), 4),
        "floor_samples": int(sum(x.n_floor for x in twin.samples.values())),
        "wall_samples": int(sum(x.n_wall for x in twin.samples.values())),
        "store": str(out),
        **{k: s[k] for k in ("profile_reason", "dropped", "dropped_why", "repaired")},
    }
    return store, summary, plan


def assemble(store: TileStore) -> TileMesh:
    """All tiles of the store in one mesh, vertices welded across tile edges."""
    m = merge_meshes([store.mesh(t) for t in store.tiles])
    key = np.round(m.vertices, 6)
    # weld only within a surface, so each surface keeps its own flat normals
    key = np.column_stack([key, np.zeros(len(key))])
    for k in range(3):
        key[m.faces[:, k], 3] = m.surface
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return TileMesh(m.vertices[first], inverse.reshape(-1)[m.faces].astype(np.int32), m.surface, m.walls)


def mesh_quality(mesh: TileMesh) -> dict:
    """Degenerate and duplicate faces, open and non-manifold edges of a mesh, its vertices welded by position.

    The ceiling, a sheet on the closed structure (``parkingtwin.geometry.mesh``), is counted apart
    (``ceiling_faces``) and left out of the rest.
    """
    ceiling = mesh.surface == Surface.CEILING
    n_ceiling = int(ceiling.sum())
    mesh = TileMesh(mesh.vertices, mesh.faces[~ceiling], mesh.surface[~ceiling], mesh.walls)
    _, inverse = np.unique(np.round(mesh.vertices, 6), axis=0, return_inverse=True)
    f = inverse.reshape(-1)[mesh.faces]
    v = mesh.vertices
    area = (
        np.linalg.norm(
            np.cross(v[mesh.faces[:, 1]] - v[mesh.faces[:, 0]], v[mesh.faces[:, 2]] - v[mesh.faces[:, 0]]), axis=1
        )
        / 2
    )
    degenerate = int(((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2]) | (area < 1e-10)).sum())
    duplicate = len(f) - len(np.unique(np.sort(f, 1), axis=0))
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), 1)
    _, count = np.unique(edges, axis=0, return_counts=True)
    tm = trimesh.Trimesh(v, mesh.faces, process=False)
    tm.merge_vertices(digits_vertex=6)
    return {"faces": len(f), "degenerate_faces": degenerate, "duplicate_faces": int(duplicate),
            "open_edges": int((count == 1).sum()), "non_manifold_edges": int((count > 2).sum()),
            "watertight": bool(tm.is_watertight), "winding_consistent": bool(tm.is_winding_consistent),
            "volume_m3": round(float(tm.volume), 3), "ceiling_faces": n_ceiling}


def _prior_parts(store: TileStore, tile, texel_m: float | None = None) -> list:
    """A tile as the map draws it (no fused colour), its floor drawn at ``texel_m`` (default: the store's)."""
    spaces, marks = store.plan_geometry()
    texel = texel_m or store.geometry.floor_texel_m
    bounds = store.grid.bounds(tile)
    return tile_scene(store.mesh(tile), bounds, tile_key(tile), {Surface.FLOOR: plan_texture(spaces, marks, bounds,
                                                                                             texel)})


def _tile_parts(store: TileStore, tile, texel_m: float | None, mode: ColourMode) -> list:
    """A tile's parts for export: coloured from its committed fusion state when it has one, else the map's drawing."""
    from .bake import BakeOptions, bake_tile, baked_scene

    if store.state_info(tile):
        return baked_scene(store, bake_tile(store, tile, store.load_state(tile), options=BakeOptions(mode)))
    return _prior_parts(store, tile, texel_m)


def prior_tile_glb(store: TileStore, tile) -> bytes:
    """One tile as the map draws it (no fused colour): what a viewer shows for a tile no frame has reached yet."""
    return scene_glb(_prior_parts(store, tile))


def export_store(store: TileStore, out: str | Path, texel_m: float | None = None, mode: ColourMode = ColourMode.C,
                 progress: bool = False, parts: dict | None = None) -> dict:
    """The whole floor as one file of the format its suffix names (``tiles/formats.py``: GLB, y-up, textured; PLY,
    z-up, a colour per surface). ``parts``: tiles already baked (:func:`bake_store`'s), not baked again."""
    from .formats import export_format

    out = Path(out)
    return export_format(out).write(store, out, texel_m, mode, progress, parts)


def whole_floor_glb(store: TileStore, out: Path, texel_m: float | None, mode: ColourMode, progress: bool,
                    parts: dict | None) -> dict:
    """The whole floor as one GLB: fused colours where observed, the map's drawing elsewhere."""
    meshes = []
    for t in tqdm(store.tiles, desc="export", unit="tile", disable=not progress, leave=False):
        meshes += (parts or {}).get(t) or _tile_parts(store, t, texel_m, mode)
    size = write_glb(
        meshes, out, extras={"parkingtwin": {"schema": store.attrs["schema"], "map": store.attrs["map"]["source"]}}
    )
    return {"path": str(out), "bytes": size, "tiles": len(store.tiles)}


def bake_store(store: TileStore, tiles: list | None = None, mode: ColourMode = ColourMode.C, progress: bool = False,
               parts: dict | None = None, states: dict | None = None, texture: str = "png") -> list:
    """Bake the dirty tiles (or ``tiles``) from their committed states into the store's GLBs. Returns the tiles;
    ``parts`` (a dict) receives each tile's meshes, for an export that follows; ``states`` (tile -> TileState)
    are committed states already in memory (the worker's snapshots), used instead of reading them back;
    ``texture``: the GLBs' texture codec (png, or jpeg for the live updates)."""
    from .bake import BakeOptions

    todo = store.dirty_tiles() if tiles is None else tiles
    for t in tqdm(todo, desc="bake", unit="tile", disable=not progress, leave=False):
        state = (states or {}).get(t) or store.load_state(t)
        _, scene, glb = bake_one(store, t, state, options=BakeOptions(mode, texture=texture))
        if parts is not None:
            parts[t] = scene
        store.write_baked(t, state.version, glb)
    return todo


def bake_one(store: TileStore, tile, state, sources=None, options=None, stamp: tuple[int, int] | None = None) -> tuple:
    """One tile's whole bake (:func:`parkingtwin.tiles.bake.bake_tile`; ``sources``, ``options``, ``stamp`` as there):
    the BakedTile, its trimesh parts and its GLB (``options.texture``) stamped with the tile, version and frames (not
    stored)."""
    from .bake import BakeOptions, bake_tile, baked_scene
    from .halo import FROM_STORE

    sources, options = sources or FROM_STORE, options or BakeOptions()
    baked = bake_tile(store, tile, state, sources, options, stamp=stamp)
    scene = baked_scene(store, baked, options.texture)
    return baked, scene, scene_glb(scene, glb_stamp(tile, baked.version, baked.frames))


def draw_preview(store: TileStore, path: str | Path, px_m: float = 0.1) -> Path:
    """A top-down PNG of the static twin: free floor, structure, parking spaces, tile grid and keys."""
    g = store.grid
    w, h = int(np.ceil(g.ni * g.size_m / px_m)), int(np.ceil(g.nj * g.size_m / px_m))
    img = np.full((h, w, 3), 255, np.uint8)

    def px(c: np.ndarray) -> np.ndarray:
        return np.round(np.column_stack([c[:, 0] / px_m, h - 1 - c[:, 1] / px_m]) * 16).astype(np.int32)

    for t in store.tiles:
        m = store.mesh(t)
        for surface, colour in ((Surface.FLOOR, (205, 205, 200)), (Surface.TOP, (70, 70, 80))):
            tri = m.vertices[m.faces[m.surface == surface]][:, :, :2]
            if len(tri):
                cv2.fillPoly(img, [px(x) for x in tri], colour, cv2.LINE_8, 4)
    spaces, marks = store.plan_geometry()
    cv2.polylines(
        img, [px(shapely.get_coordinates(s.exterior)) for s in spaces], True, (40, 140, 40), 1, cv2.LINE_AA, 4
    )
    for t in store.tiles:
        x0, y0, x1, y1 = g.bounds(t)
        p0, p1 = px(np.array([[x0, y0], [x1, y1]])) // 16
        cv2.rectangle(img, (int(p0[0]), int(p1[1])), (int(p1[0]), int(p0[1])), (200, 120, 60), 1)
        cv2.putText(
            img,
            tile_key(t),
            (int(p0[0]) + 4, int(p1[1]) + 16),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.4,
            (200, 120, 60),
            1,
            cv2.LINE_AA,
        )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img[:, :, ::-1])
    return path

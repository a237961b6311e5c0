"""A twin without a map (``parkingtwin reconstruct --no-map``): the geometry from the frames' own depth, coloured as
the tiled twin is.

The geometry is Open3D's TSDF fusion of the depth (:mod:`parkingtwin.depth_fusion`, voxel ``voxel_m``); its mesh's
vertices are then coloured by the method's fusion (:mod:`parkingtwin.mesh_fusion`: the model's depth by ray casting,
the vehicle mask, the four weights, LAB accumulators), and vertices no frame coloured keep the TSDF's mean colour.
Without a map nothing says where the floor and walls are, so a parked car is geometry like any other: it stays in the
twin (the map's geometry is what removes vehicles), and the world frame is the recording's fixed frame (z up).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import trimesh
from tqdm import tqdm

from parkingtwin.binning import bin_factor, bin_frame
from parkingtwin.depth_fusion import DepthFusion
from parkingtwin.errors import InputError
from parkingtwin.frame_source import FrameSource
from parkingtwin.fusion import ColourMode
from parkingtwin.mesh_fusion import MeshFusion
from parkingtwin.params import Params

from .export import write_glb

__all__ = ["reconstruct_without_map"]


def _frames(ds: FrameSource, params: Params):
    """The dataset's frames binned as fusion bins them: (rgb, depth, K, T_wc) each."""
    b = bin_factor(ds.K.width, params.fusion.max_width_px)
    for i in range(len(ds)):
        f = ds.frame(i)
        rgb, depth, K = bin_frame(f.rgb, f.depth, ds.K, b) if b > 1 else (f.rgb, f.depth, ds.K)
        yield rgb, depth, K, f.T_wc


def reconstruct_without_map(ds: FrameSource, out: str | Path, params: Params, mode: ColourMode = ColourMode.C,
                            voxel_m: float = 0.05, progress: bool = False) -> dict:
    """Fuse the frames of ``ds`` into a vertex-coloured mesh written as
    the GLB ``out``; two passes over the frames (depth, then colour). Returns the figures: frames, vertices,
    faces, vertices coloured by the method, seconds per pass, GLB bytes."""
    t0 = time.perf_counter()
    tsdf = DepthFusion(voxel_m=voxel_m)
    for rgb, depth, K, T in tqdm(_frames(ds, params), total=len(ds), desc="depth", unit="frame",
                                 disable=not progress):
        tsdf.integrate(rgb, depth, K, T)
    v, faces, tsdf_rgb = tsdf.mesh()
    if not len(faces):
        raise InputError(getattr(ds, "root", "the dataset"), "its depth gives no surface (every depth is 0 or "
                         "beyond 20 m)", "check the depth images and their scale")
    t1 = time.perf_counter()
    fusion = MeshFusion(v, faces, params.dynamic, params.weights)
    for rgb, depth, K, T in tqdm(_frames(ds, params), total=len(ds), desc="colour", unit="frame",
                                 disable=not progress):
        fusion.fuse(rgb, depth, K, T)
    rgb, seen = fusion.colours(mode)
    rgb = np.where(seen[:, None], rgb, tsdf_rgb)
    mesh = trimesh.Trimesh(v, faces, vertex_colors=rgb, process=False, metadata={"name": "twin"})
    size = write_glb([mesh], out, {"parkingtwin": {"map": None, "voxel_m": voxel_m, "colour_mode": mode}})
    t2 = time.perf_counter()
    return {"frames": len(ds), "vertices": int(len(v)), "faces": int(len(faces)),
            "vertices_coloured": int(seen.sum()), "depth_s": round(t1 - t0, 2), "colour_s": round(t2 - t1, 2),
            "glb": str(out), "glb_bytes": size, "voxel_m": voxel_m}

"""Exports for engines and viewers: per-tile and whole-floor GLB (glTF is y-up), PLY, (the 3D Tiles tileset is
``tiles.tileset``).

World is z-up (DESIGN.md); glTF is y-up. The one conversion, ``(x, y, z) -> (x, z, -y)``, happens here.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from parkingtwin.geometry import Surface, TileMesh

from .glb_bytes import encode_state, state_extra, with_view_targets

__all__ = ["PART_NAMES", "STRUCTURE", "SURFACE_RGB", "Y_UP", "encode_texture", "part_name", "scene_glb", "tile_scene",
           "write_glb", "write_ply"]


Y_UP = np.array([[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]], float)
SURFACE_RGB = np.array([(132, 132, 128), (206, 204, 196), (96, 96, 96), (170, 170, 166), (80, 80, 80), (190, 190, 186)],
                       np.uint8)


def _part(mesh: TileMesh, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    faces = mesh.faces[keep]
    used, inverse = np.unique(faces, return_inverse=True)
    return mesh.vertices[used], inverse.reshape(-1, 3)


# a tile GLB's textured parts by surface (the names engines and the viewers see), and the untextured rest
PART_NAMES = {Surface.FLOOR: "floor", Surface.WALL: "walls", Surface.CEILING: "ceiling"}
STRUCTURE = "structure"


def part_name(name: str, part: str | Surface) -> str:
    """A tile GLB part's mesh name: ``<tile>_floor``, ``_ceiling``, ``_walls`` (a Surface's, :data:`PART_NAMES`) or
    ``_structure``."""
    return f"{name}_{PART_NAMES[part] if isinstance(part, Surface) else part}"


def encode_texture(image: np.ndarray, texture: str = "png") -> bytes:
    """(H, W, 3) uint8 sRGB as the bytes a GLB export embeds for it: ``texture`` png (PIL's level 6) or jpeg (PIL's
    quality 75), exactly as trimesh writes them, so a texture swapped into a GLB equals a whole export's."""
    with io.BytesIO() as f:
        Image.fromarray(image).save(f, format="JPEG" if texture == "jpeg" else "png")
        return f.getvalue()


def _textured(v: np.ndarray, f: np.ndarray, uv: np.ndarray, image: np.ndarray, name: str,
              texture: str = "png", state: np.ndarray | None = None) -> trimesh.Trimesh:
    img = Image.fromarray(image)
    if texture == "jpeg":  # trimesh writes a JPEG-tagged image as JPEG (PIL's quality 75), anything else as PNG
        img.format = "JPEG"
    # single-sided (glTF's default): the ceiling, facing down, is not drawn in a view from above
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=img, metallicFactor=0.0,
                                                   roughnessFactor=0.9, doubleSided=False)
    metadata = {"name": name, **(state_extra(encode_state(state)) if state is not None else {})}
    return trimesh.Trimesh(v, f, visual=trimesh.visual.TextureVisuals(uv=uv, material=material), process=False,
                           metadata=metadata)


def tile_scene(mesh: TileMesh, bounds: tuple[float, float, float, float] | None = None, name: str = "tile",
               images: dict[Surface, np.ndarray] | None = None, wall_uv: np.ndarray | None = None,
               texture: str = "png", states: dict[Surface, np.ndarray] | None = None) -> list[trimesh.Trimesh]:
    """One tile as trimesh meshes, still z-up: the floor, the walls, the ceiling and the rest of the structure;
    textures written as ``texture`` (png, or jpeg for the live updates) when the scene is exported; ``states``: each
    textured surface's (H, W) uint8 TexelState, as its texture (into its mesh's extras, :data:`STATE_EXTRA`).

    Args:
        images: per surface, its texture: ``Surface.FLOOR`` (N, N, 3) uint8 sRGB, row 0 at the tile's max y;
            ``Surface.CEILING`` (Nc, Nc, 3) the same; ``Surface.WALL`` the (Ha, Wa, 3) uint8 atlas, with ``wall_uv``
            (4 W, 2) the texture coordinates of the wall vertices in the mesh's order (four per wall segment, as
            :func:`parkingtwin.geometry.mesh.tile_mesh` builds them). A surface without one: a colour per surface.
    """
    images = images or {}
    floor_texture, ceiling_texture, wall_atlas = (images.get(s) for s in (Surface.FLOOR, Surface.CEILING,
                                                                          Surface.WALL))
    out = []
    rest = np.ones(len(mesh.faces), bool)
    for surface, image_of_surface in ((Surface.FLOOR, floor_texture), (Surface.CEILING, ceiling_texture)):
        keep = mesh.surface == surface
        if image_of_surface is None or bounds is None or not keep.any():
            continue
        v, f = _part(mesh, keep)
        out.append(_textured(v, f, (v[:, :2] - bounds[:2]) / (bounds[2] - bounds[0]), image_of_surface,
                             part_name(name, surface), texture, (states or {}).get(surface)))
        rest &= ~keep
    keep = rest & (mesh.surface == Surface.CEILING)
    if keep.any():  # always a part of its own, so that viewers can tell it (and hide it) by name; no 1 x 1 texture
        v, f = _part(mesh, keep)
        out.append(trimesh.Trimesh(v, f, vertex_colors=np.broadcast_to(SURFACE_RGB[Surface.CEILING], (len(v), 3)),
                                   process=False, metadata={"name": part_name(name, Surface.CEILING)}))
        rest &= ~keep
    if wall_atlas is not None and wall_uv is not None and len(wall_uv):
        keep = mesh.surface == Surface.WALL
        v, f = _part(mesh, keep)
        if len(v) != len(wall_uv):
            raise ValueError(f"tile {name}: {len(v)} wall vertices but {len(wall_uv)} wall texture coordinates")
        out.append(_textured(v, f, wall_uv, wall_atlas, part_name(name, Surface.WALL), texture,
                             (states or {}).get(Surface.WALL)))
        rest &= ~keep
    if rest.any():
        faces = mesh.faces[rest]
        used, inverse = np.unique(faces, return_inverse=True)
        rgb = np.zeros((len(mesh.vertices), 3), np.uint8)
        for k in range(3):
            rgb[mesh.faces[:, k]] = SURFACE_RGB[mesh.surface]
        out.append(trimesh.Trimesh(mesh.vertices[used], inverse.reshape(-1, 3), vertex_colors=rgb[used],
                                   process=False, metadata={"name": part_name(name, STRUCTURE)}))
    return out


def scene_glb(parts: list[trimesh.Trimesh], extras: dict | None = None) -> bytes:
    """z-up meshes as the bytes of one y-up GLB; ``extras`` land in the glTF scene's extras (e.g. a tile's version)."""
    scene = trimesh.Scene()
    for k, m in enumerate(parts):
        c = m.copy().apply_transform(Y_UP)
        src, dst = (getattr(getattr(x.visual, "material", None), "baseColorTexture", None) for x in (m, c))
        if dst is not None and getattr(src, "format", None) == "JPEG":  # the copy's image lost the codec tag
            dst.format = "JPEG"
        scene.add_geometry(c, geom_name=m.metadata.get("name", f"mesh{k}"))
    if extras:
        scene.metadata.update(extras)
    return with_view_targets(scene.export(file_type="glb"))


def write_glb(parts: list[trimesh.Trimesh], path: str | Path, extras: dict | None = None) -> int:
    """Write z-up meshes as one y-up GLB; returns its size in bytes."""
    data = scene_glb(parts, extras)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_bytes(data)
    return len(data)


def write_ply(mesh: TileMesh, path: str | Path, vertex_rgb: np.ndarray | None = None) -> int:
    """Write a mesh as binary PLY in world coordinates (z-up, metres), vertices welded; returns bytes written."""
    rgb = vertex_rgb
    if rgb is None:
        rgb = np.zeros((len(mesh.vertices), 3), np.uint8)
        for k in range(3):
            rgb[mesh.faces[:, k]] = SURFACE_RGB[mesh.surface]
    m = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=rgb, process=False)
    data = m.export(file_type="ply")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_bytes(data)
    return len(data)

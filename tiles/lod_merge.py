"""A coarser level's content from its children's GLBs: floors and ceilings as one texture mosaic each, walls in one
atlas, the rest merged plane by plane.

A tile's floor (and ceiling) texture covers its tile square (u along +x, v along +y), so the squares of a parent's
children paste into one mosaic over the parent's extent, and the floor becomes the union of the children's floors,
triangulated once (:func:`parkingtwin.geometry.planar.merge_coplanar`): no vertex along an inner tile border, no
crack. Other textured parts (the walls' atlases) are shrunk and shelf-packed into one atlas; untextured structure is
merged per plane and colour, its parts narrower than the level's geometric error dropped (wall tops, thin slivers).
Everything is read and written as GLB bytes (y-up); the merging works in the world frame (z-up, metres).
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass

import numpy as np
import shapely
import trimesh
from PIL import Image
from shapely.geometry.base import BaseGeometry

from parkingtwin.geometry import Surface
from parkingtwin.geometry.planar import merge_coplanar, merge_flat

from .export import PART_NAMES, STRUCTURE, Y_UP
from .glb_bytes import with_view_targets

__all__ = ["PAD_PX", "Part", "merge_glbs", "pack_shelves", "read_parts"]

PAD_PX = 2  # texels of edge repeated around each packed image, so filtering at a sub-image's border stays inside it
_WORLD_FROM_GLB = np.linalg.inv(Y_UP)[:3, :3]
FLOOR, CEILING = PART_NAMES[Surface.FLOOR], PART_NAMES[Surface.CEILING]
MOSAIC_ROLES = (FLOOR, CEILING)


@dataclass
class Part:
    """One mesh of a GLB in the world frame: its role (floor, ceiling, walls, structure), (V, 3) vertices metres,
    (F, 3) faces, and either (V, 2) uv with its image or (V, 4) uint8 vertex colours."""

    role: str
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray | None = None
    image: Image.Image | None = None
    rgba: np.ndarray | None = None


def _role(name: str, textured: bool) -> str:
    for role in MOSAIC_ROLES:
        if name.endswith(role) or name.endswith(role + "_plain"):
            return role
    return PART_NAMES[Surface.WALL] if textured else STRUCTURE


def read_parts(glb: bytes) -> list[Part]:
    """A GLB's meshes as :class:`Part` s, in the world frame (z-up)."""
    scene = trimesh.load(io.BytesIO(glb), file_type="glb", force="scene", process=False)
    out = []
    for m in scene.dump():
        if not len(m.faces):
            continue
        v = np.asarray(m.vertices, float) @ _WORLD_FROM_GLB.T
        image = getattr(getattr(m.visual, "material", None), "baseColorTexture", None)
        uv = getattr(m.visual, "uv", None)
        name = str(m.metadata.get("name", ""))
        if image is not None and uv is not None and len(uv) == len(v):
            out.append(Part(_role(name, True), v, np.asarray(m.faces), np.asarray(uv, float), image.convert("RGB")))
            continue
        c = getattr(m.visual, "vertex_colors", None)
        rgba = np.asarray(c, np.uint8) if c is not None and len(c) == len(v) else np.full((len(v), 4), 160, np.uint8)
        out.append(Part(_role(name, False), v, np.asarray(m.faces), rgba=rgba))
    return out


def _square(p: Part) -> tuple[float, float, float, float] | None:
    """The world rectangle (x0, y0, x1, y1) a part's image covers when its uv is (x, y) scaled and shifted (a tile's
    floor or ceiling, a mosaic), else None."""
    a = np.column_stack([p.vertices[:, :2], np.ones(len(p.vertices))])
    coef, *_ = np.linalg.lstsq(a, p.uv, rcond=None)
    if np.abs(a @ coef - p.uv).max() > 1e-4 or abs(coef[1, 0]) > 1e-6 or abs(coef[0, 1]) > 1e-6:
        return None
    if abs(coef[0, 0]) < 1e-9 or abs(coef[1, 1]) < 1e-9:
        return None
    x0, y0 = -coef[2, 0] / coef[0, 0], -coef[2, 1] / coef[1, 1]
    return x0, y0, x0 + 1 / coef[0, 0], y0 + 1 / coef[1, 1]


def _mosaic(parts: list[tuple[Part, tuple]], role: str, max_px: int, min_texel_m: float, fill_m: float,
            under: BaseGeometry | None = None) -> tuple[Part, float]:
    """One part of ``role`` over the parts' rectangles: their images pasted at a texel at least twice theirs (and
    ``min_texel_m``), at most ``max_px`` a side; their faces merged, gaps narrower than ``fill_m`` filled
    (:func:`~parkingtwin.geometry.planar.merge_flat`) and ``under`` (world xy) added to what faces up. Returns it
    and its texel (metres)."""
    rects = np.array([r for _, r in parts])
    x0, y0, x1, y1 = rects[:, 0].min(), rects[:, 1].min(), rects[:, 2].max(), rects[:, 3].max()
    t = max(min_texel_m, 2 * max((r[2] - r[0]) / p.image.width for p, r in parts))
    t = max(t, max(x1 - x0, y1 - y0) / max_px)
    # (a hundredth of a texel of rounding in the children's squares is not a texel more)
    w, h = max(1, math.ceil((x1 - x0) / t - 0.01)), max(1, math.ceil((y1 - y0) / t - 0.01))
    pasted = []
    for p, r in parts:
        c0, r0 = round((r[0] - x0) / t), round((y1 - r[3]) / t)
        cw, rh = max(1, round((r[2] - r[0]) / t)), max(1, round((r[3] - r[1]) / t))
        pasted.append((r0, c0, np.asarray(p.image.resize((cw, rh), Image.Resampling.BOX), np.float32)))
    canvas = np.empty((h, w, 3), np.float32)
    canvas[:] = np.mean([img.mean((0, 1)) for _, _, img in pasted], 0)  # where no child is: never drawn
    for r0, c0, img in pasted:
        canvas[r0:r0 + img.shape[0], c0:c0 + img.shape[1]] = img[: h - r0, : w - c0]
    v = np.concatenate([p.vertices for p, _ in parts])
    f = np.concatenate([p.faces + o for (p, _), o in zip(parts, np.cumsum([0] + [len(p.vertices) for p, _ in parts]),
                                                          strict=False)])
    mv, mf = merge_flat(v, f, fill_m, shapely.union_all(shapely.box(*rects.T)), under)
    uv = np.column_stack([(mv[:, 0] - x0) / (w * t), 1.0 - (y1 - mv[:, 1]) / (h * t)])
    return Part(role, mv, mf, uv, Image.fromarray(np.clip(canvas + 0.5, 0, 255).astype(np.uint8))), t


def pack_shelves(sizes: list[tuple[int, int]], pad: int = PAD_PX) -> tuple[np.ndarray, int, int]:
    """Shelf-pack images of (h, w) pixels, each with ``pad`` pixels around it. Returns (N, 2) top-left (row, col)
    of each image's own pixels, and the atlas's height and width."""
    if not sizes:
        return np.zeros((0, 2), int), 0, 0
    hw = np.asarray(sizes, int) + 2 * pad
    width = max(int(hw[:, 1].max()), math.ceil(math.sqrt(float((hw[:, 0] * hw[:, 1]).sum())) * 1.15))
    at = np.zeros((len(sizes), 2), int)
    x = y = shelf = 0
    for k in np.argsort(-hw[:, 0], kind="stable"):  # tallest first: each shelf's height is its first image's
        if x + hw[k, 1] > width:
            x, y, shelf = 0, y + shelf, 0
        at[k] = (y + pad, x + pad)
        x, shelf = x + hw[k, 1], max(shelf, int(hw[k, 0]))
    return at, y + shelf, width


def _shrink(image: Image.Image, factor: float) -> np.ndarray:
    h, w = max(1, round(image.height / factor)), max(1, round(image.width / factor))
    return np.asarray(image.resize((w, h), Image.Resampling.BOX))


def _atlas(textured: list[Part], max_px: int) -> tuple[Part, float]:
    """Textured parts in one atlas, each image shrunk by at least 2 (more where ``max_px`` bites), shelf-packed."""
    factor = 2.0
    images = [_shrink(p.image, factor) for p in textured]
    at, h, w = pack_shelves([a.shape[:2] for a in images])
    for _ in range(8):  # shrink more where the bound bites (the padding does not shrink: a few rounds)
        if max(h, w) <= max_px:
            break
        factor *= max(h, w) / max_px * 1.02
        images = [_shrink(p.image, factor) for p in textured]
        at, h, w = pack_shelves([a.shape[:2] for a in images])
    atlas = np.zeros((h, w, 3), np.uint8)
    uvs = []
    for p, a, (r, c) in zip(textured, images, at, strict=False):
        atlas[r - PAD_PX: r + a.shape[0] + PAD_PX, c - PAD_PX: c + a.shape[1] + PAD_PX] = np.pad(
            a, ((PAD_PX, PAD_PX), (PAD_PX, PAD_PX), (0, 0)), mode="edge")
        uv = np.clip(p.uv, 0.0, 1.0)  # trimesh's uv: v up from the image's bottom
        uvs.append(np.column_stack([(c + uv[:, 0] * a.shape[1]) / w, 1.0 - (r + (1.0 - uv[:, 1]) * a.shape[0]) / h]))
    v, f = _stack(textured)
    return Part(PART_NAMES[Surface.WALL], v, f, np.concatenate(uvs), Image.fromarray(atlas)), factor


def _stack(parts: list[Part]) -> tuple[np.ndarray, np.ndarray]:
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts])
    return (np.concatenate([p.vertices for p in parts]),
            np.concatenate([p.faces + o for p, o in zip(parts, offsets, strict=False)]))


def _plain(parts: list[Part], role: str, min_width_m: float) -> Part | None:
    """Vertex-coloured parts merged per plane and colour, parts narrower than ``min_width_m`` dropped."""
    v, f = _stack(parts)
    rgba = np.concatenate([p.rgba for p in parts])
    colours, label = np.unique(rgba[f[:, 0]], axis=0, return_inverse=True)
    label = label.ravel()
    if role in MOSAIC_ROLES:  # a floor or ceiling: closed over what the level drops, as a mosaic is
        clip = shapely.box(v[:, 0].min(), v[:, 1].min(), v[:, 0].max(), v[:, 1].max())
        merged = [merge_flat(v, f[label == c], min_width_m, clip) for c in range(len(colours))]
        mv, mf = _stack([Part(role, a, b) for a, b in merged])
        ml = np.concatenate([np.full(len(b), c) for c, (_, b) in enumerate(merged)])
    else:
        mv, mf, ml = merge_coplanar(v, f, label, min_width_m)
    if not len(mf):
        return None
    out = np.zeros((len(mv), 4), np.uint8)
    out[mf.ravel()] = colours[np.repeat(ml, 3)]
    return Part(role, mv, mf, rgba=out)


def _mesh(p: Part, texture: str) -> trimesh.Trimesh:
    if p.image is None:
        return trimesh.Trimesh(p.vertices, p.faces, vertex_colors=p.rgba, process=False)
    img = p.image
    if texture == "jpeg":
        img.format = "JPEG"
    material = trimesh.visual.material.PBRMaterial(baseColorTexture=img, metallicFactor=0.0, roughnessFactor=0.9,
                                                   doubleSided=False)
    return trimesh.Trimesh(p.vertices, p.faces, process=False,
                           visual=trimesh.visual.TextureVisuals(uv=p.uv, material=material))


def _tops(parts: list[Part]) -> BaseGeometry:
    """The world-xy footprint of the parts' faces that face up above the floor (structure tops)."""
    out = []
    for p in parts:
        t = p.vertices[p.faces]
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        up = (n[:, 2] > 1e-9) & (t[:, :, 2].min(1) > 0.01)
        if up.any():
            q = t[up][:, :, :2]
            out.append(shapely.polygons(np.concatenate([q, q[:, :1]], 1)))
    return shapely.union_all(np.concatenate(out), grid_size=1e-4) if out else shapely.Polygon()


def _merged(parts: list[Part], max_px: int, min_width_m: float) -> tuple[list[tuple[str, Part]], float]:
    """The coarser parts, named, and the factor their texels grew by (the largest of the mosaics' and atlas's).
    Where the level drops a structure top, the floor is laid under it (no hole to look through)."""
    out, plains, factors = [], [], []
    for role, name in ((CEILING, f"{CEILING}_plain"), (FLOOR, f"{FLOOR}_plain"), (STRUCTURE, STRUCTURE)):
        plain = [p for p in parts if p.role == role and p.image is None]
        if plain and (part := _plain(plain, role, min_width_m)) is not None:
            plains.append((name, part))
    structure = [p for p in parts if p.role == STRUCTURE and p.image is None]
    dropped = _tops(structure).difference(_tops([q for n, q in plains if n == STRUCTURE])) if structure else None
    square = {id(p): _square(p) for p in parts if p.image is not None and p.role in MOSAIC_ROLES}  # (one fit each)
    child_texel = max([(r[2] - r[0]) / p.image.width for p in parts if (r := square.get(id(p))) is not None] or [0.0])
    walls = []
    for role in MOSAIC_ROLES:
        textured = [p for p in parts if p.role == role and p.image is not None]
        walls += [p for p in textured if square[id(p)] is None]
        squares = [(p, square[id(p)]) for p in textured if square[id(p)] is not None]
        if squares:
            part, t = _mosaic(squares, role, max_px, 2 * child_texel, min_width_m, dropped if role == FLOOR else None)
            out.append((role, part))
            factors.append(t / child_texel)
    walls += [p for p in parts if p.role not in MOSAIC_ROLES and p.image is not None]
    if walls:
        part, factor = _atlas(walls, max_px)
        out.append((PART_NAMES[Surface.WALL], part))
        factors.append(factor)
    return out + plains, max(factors or [2.0])


def merge_glbs(glbs: list[bytes], max_px: int = 2048, texture: str = "jpeg", extras: dict | None = None,
               min_width_m: float = 0.0) -> tuple[bytes, float]:
    """One coarser GLB of several (the module's account); planar parts narrower than ``min_width_m`` dropped.
    Returns the GLB and the factor the textures' texel grew by (2, or more where ``max_px`` bit)."""
    parts = [p for glb in glbs for p in read_parts(glb)]
    named, factor = _merged(parts, max_px, min_width_m)
    scene = trimesh.Scene()
    for name, part in named:
        scene.add_geometry(_mesh(part, texture).apply_transform(Y_UP), geom_name=name)
    if extras:
        scene.metadata.update(extras)
    return with_view_targets(scene.export(file_type="glb")), factor

"""M_dyn: training-free vehicle masks from four geometric constraint fields and a fusion rule.

The fields (the paper's thresholds): *normal* (the observed surface faces up: n . e_z > cos 20 deg), *height* (the
back-projected point is 0.5-2.5 m above the floor), *edge* (|grad D| > 1.0 m per pixel, Sobel), *inconsistency*
(the observation is in front of the static model: D_M - D > 0.3 m). Ours: the inconsistency is taken against the
nearest model surface within ``silhouette_px`` (12 at 1280 wide) along the row, so that a wall's or a column's
vertical edge a few pixels off (the map's error, the pose's, the sensor's mixed pixels at the edge) is not a vehicle:
on an ICPARK region those edges were most of the mask's false pixels (precision 0.80 without, 0.97 with); and, in a
run at least ``between_px`` wide, in front of its own pixel's surface and explained by no surface near it, so that a
car just beside a column's edge is still a vehicle (:func:`_inconsistent`). Rules, selectable:

- ``paper``: the AND of all four, as written (it keeps only boundary pixels)
- ``paper_dilate``: that AND dilated by 5 px (the authors' code)
- ``edge_seeded``: components of (inconsistent and above 0.1 m) that an AND seed touches
- ``core`` (default): a depth-and-height core (inconsistent and in the height band), grown over the inconsistent
  pixels above 0.1 m it touches and the depth holes within ``glass_px`` of them (a car's glass returns sparse
  points at the car's depth), small blobs dropped; the depth holes it encloses joined (:func:`_holes_on_vehicles`:
  a dark body's), those it only touches not (above a roof they are the sensor's range edge, beside a car the far
  wall); extended down to the floor (:func:`_down_to_the_floor`: a car's wheels and sills agree with the floor's
  depth); holes closed; not dilated (the mask is the best estimate of the vehicle's pixels: dilating it by the
  authors' 5 px cost 0.02 IoU on the benchmark); fusion keeps its own guard band round the mask
  (:func:`parkingtwin.fusion.colour_pixels`). It runs on the fields decimated to about ``mask_width_px`` (320) wide
  and is interpolated back to full size (:func:`_upsample`): on the sim's GT masks that scored higher than full
  resolution at 640 x 360 (IoU 0.848 against 0.836) and at 1280 x 720 (0.845 against 0.844), and 3.6x and 20x
  faster. Normals and edges clean nothing here and are kept for the paper's rules.
  ``benchmarks/bench_dynamic.py`` measures every rule on the sim's GT masks.
"""

from __future__ import annotations

import cv2
import numpy as np

from .camera import Intrinsics
from .params import DynamicParams  # with the other parameters, for one TOML file

__all__ = ["DynamicParams", "RULES", "constraint_fields", "vehicle_mask", "frame_mask"]

RULES = ("paper", "paper_dilate", "edge_seeded", "core")


def _backproject(depth: np.ndarray, K: Intrinsics, T_wc: np.ndarray) -> np.ndarray:
    """(H, W) z-depth -> (H, W, 3) world points."""
    H, W = depth.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    pc = np.stack([(u - K.cx) / K.fx * depth, (v - K.cy) / K.fy * depth, depth], -1)
    return pc @ T_wc[:3, :3].T.astype(np.float32) + T_wc[:3, 3].astype(np.float32)


def _rise(shape: tuple[int, int], K: Intrinsics, T_wc: np.ndarray) -> np.ndarray:
    """(H, W) float32: the world height a pixel's ray gains per metre of z-depth (a point at z-depth d is at height
    ``rise * d + T_wc[2, 3]``; the z row of :func:`_backproject`)."""
    H, W = shape
    r = T_wc[2, :3].astype(np.float32)
    u = (np.arange(W, dtype=np.float32) - K.cx) / K.fx * r[0]
    v = (np.arange(H, dtype=np.float32) - K.cy) / K.fy * r[1]
    return v[:, None] + u[None, :] + r[2]


def _inconsistent(depth: np.ndarray, dm: np.ndarray, params: DynamicParams) -> np.ndarray:
    """(H, W) bool: the observation is in front of the static model by ``inconsistency_m``.

    In front of the nearest model surface within ``silhouette_px`` along the row: a wall's edge a little off is no
    vehicle. Or in front of its own pixel's surface, behind a nearer one close by and explained by none (no model
    surface within ``silhouette_px`` at its depth), in a run at least ``between_px`` wide along the row: a car just
    beside a column's edge; the run's width keeps out the sensor's mixed pixels at an edge, which lie between the
    two surfaces too. Pixel counts are at 1280 wide.

    Args:
        depth: (H, W) float32 observed z-depth, metres, 0 invalid. dm: (H, W) D_M, inf where no surface.
    """
    W, thr = depth.shape[1], params.inconsistency_m
    valid = depth > 0
    r = int(round(params.silhouette_px * W / 1280.0))
    if r <= 0:
        return valid & (dm - depth > thr)
    near = valid & (cv2.erode(dm, np.ones((1, 2 * r + 1), np.uint8)) - depth > thr)
    w = int(round(params.between_px * W / 1280.0))
    if w <= 0:
        return near
    between = valid & ~near & (dm - depth > thr)
    v, u = np.nonzero(between)  # few: the pixels behind a near surface and in front of their own
    pad = np.pad(dm, ((0, 0), (r, r)), constant_values=np.inf)
    explained = np.zeros(len(v), bool)
    for s in range(2 * r + 1):  # one gather per column offset
        explained |= np.abs(depth[v, u] - pad[v, u + s]) <= thr
    between[v[explained], u[explained]] = False
    if w > 1:  # the runs at least w long: each start of w in a row, and the w pixels from it
        k = np.ones((1, w), np.uint8)
        between = cv2.dilate(cv2.erode(between.astype(np.uint8), k, anchor=(0, 0)), k, anchor=(w - 1, 0)).astype(bool)
    return near | between


def constraint_fields(depth: np.ndarray, static_depth: np.ndarray, K: Intrinsics, T_wc: np.ndarray,
                      params: DynamicParams = DynamicParams(), full: bool | None = None) -> dict[str, np.ndarray]:
    """The constraint fields as (H, W) bool, plus ``valid`` (depth observed) and ``z`` (height, metres).

    ``full`` (default: unless the rule is ``core``) adds ``normal`` and ``edge``; the core rule needs only the
    height and inconsistency fields, and the normals cost a third of the fields' time.

    Args:
        depth: (H, W) float32 observed z-depth, metres, 0 invalid. static_depth: (H, W) D_M, 0 where no surface.
    """
    valid = depth > 0
    dm = np.where(static_depth > 0, static_depth, np.inf)
    inconsistent = _inconsistent(depth, dm, params)
    lo, hi = params.height_m
    out = {"inconsistent": inconsistent, "valid": valid, "rise": _rise(depth.shape, K, T_wc),
           "eye_z": np.float32(T_wc[2, 3]), "depth": depth}
    if not (params.rule != "core" if full is None else full):
        z = out["rise"] * depth + out["eye_z"]
        return out | {"height": valid & (z >= lo) & (z <= hi), "z": z}
    P = _backproject(depth, K, T_wc)
    z = P[..., 2]
    # normals of the observed surface from neighbouring points (central differences)
    dx = np.zeros_like(P)
    dy = np.zeros_like(P)
    dx[:, 1:-1] = P[:, 2:] - P[:, :-2]
    dy[1:-1] = P[2:] - P[:-2]
    n = np.cross(dx, dy)
    n /= np.linalg.norm(n, axis=-1, keepdims=True) + 1e-9
    normal = np.abs(n[..., 2]) > np.cos(np.radians(params.normal_deg))
    gx = cv2.Sobel(depth, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(depth, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    edge = np.hypot(gx, gy) > params.edge_m_per_px
    return out | {"normal": normal & valid, "height": valid & (z >= lo) & (z <= hi), "edge": edge & valid, "z": z}


def _grow(seed: np.ndarray, region: np.ndarray) -> np.ndarray:
    """Connected components (8-neighbour) of ``region | seed`` that contain a seed pixel."""
    n, labels = cv2.connectedComponents((region | seed).astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    keep[labels[seed]] = True  # (no np.unique: it sorted the labels, a third of the growth's time)
    keep[0] = False
    return keep[labels]


def vehicle_mask(
    f: dict[str, np.ndarray], params: DynamicParams = DynamicParams(), rule: str | None = None
) -> np.ndarray:
    """(H, W) bool vehicle pixels by ``rule`` (default ``params.rule``); the paper's rules need ``full`` fields."""
    rule = rule or params.rule
    if rule not in RULES:
        raise ValueError(f"unknown vehicle-mask rule {rule!r} ({', '.join(RULES)})")
    H, W = f["valid"].shape
    scale = W / 1280.0  # the paper's 5 px are at 1280 x 720
    if rule != "core":
        AND = f["normal"] & f["height"] & f["edge"] & f["inconsistent"]
        if rule == "paper":
            return AND
        if rule == "edge_seeded":
            return _grow(AND, f["inconsistent"] & (f["z"] >= params.grow_floor_m) & (f["z"] <= params.height_m[1]))
        r = max(1, int(round(params.dilate_px * scale)))
        return cv2.dilate(AND.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1,) * 2)).astype(
            bool
        )
    k = max(1, round(W / params.mask_width_px))
    if k > 1:
        m = _core({name: a[::k, ::k] if np.ndim(a) == 2 else a for name, a in f.items()}, params, scale / k)
        return _upsample(m, k, (H, W))
    return _core(f, params, scale)


def _upsample(m: np.ndarray, k: int, shape: tuple[int, int]) -> np.ndarray:
    """The (h, w) bool mask of every k-th pixel back at (H, W): interpolated between the samples (sample (i, j) is
    pixel (k i, k j)) and cut at one half, so that the mask's edge lies midway between a sample in and one out, not a
    block's width to one side as repeating each sample over its block put it."""
    H, W = shape
    M = np.float32([[1.0 / k, 0, 0], [0, 1.0 / k, 0]])
    up = cv2.warpAffine(m.astype(np.float32), M, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                        borderMode=cv2.BORDER_REPLICATE)
    return up > 0.5


def frame_mask(depth: np.ndarray, static_depth: np.ndarray, K: Intrinsics, T_wc: np.ndarray,
               params: DynamicParams = DynamicParams()) -> np.ndarray:
    """(H, W) bool vehicle pixels of one frame by ``params.rule``: ``vehicle_mask(constraint_fields(...))``, with the
    core rule's fields computed on the decimated pixels only, the only ones the rule reads.

    Args:
        depth: (H, W) float32 observed z-depth, metres, 0 invalid. static_depth: (H, W) D_M, 0 where no surface.
    """
    H, W = depth.shape
    k = max(1, round(W / params.mask_width_px)) if params.rule == "core" else 1
    if k == 1:
        return vehicle_mask(constraint_fields(depth, static_depth, K, T_wc, params), params)
    # every k-th pixel of the frame is a pixel of a camera with focal lengths and principal point divided by k
    Kk = Intrinsics(K.fx / k, K.fy / k, K.cx / k, K.cy / k, -(-W // k), -(-H // k))
    m = _core(constraint_fields(depth[::k, ::k], static_depth[::k, ::k], Kk, T_wc, params), params, W / 1280.0 / k)
    return _upsample(m, k, (H, W))


def _enclosed(hole: np.ndarray, m: np.ndarray, share: float, neck_px: int) -> np.ndarray:
    """(H, W) bool: the pixels of the pieces of ``hole`` whose rim (the pixels with depth round the piece) lies at least
    ``share`` on the mask ``m``: a dark body's hole inside its car, not the wall's or the far range's. Pieces joined
    by a neck up to ``2 neck_px`` wide are judged apart (the sensor's holes on a car often run into those beside it).
    """
    if share > 1 or not hole.any():
        return np.zeros(hole.shape, bool)
    k = np.ones((3, 3), np.uint8)
    core = cv2.erode(hole.astype(np.uint8), k, iterations=neck_px) if neck_px else hole.astype(np.uint8)
    n, label = cv2.connectedComponents(core, connectivity=8)
    # each pixel near a piece: that piece (where two are near, the larger label: their rims are few pixels)
    near = cv2.dilate(label.astype(np.float32), k, iterations=1 + neck_px).astype(np.int64)
    ring = ~hole & (near > 0)
    keep = np.bincount(near[ring & m], minlength=n) >= share * np.maximum(np.bincount(near[ring], minlength=n), 1)
    keep[0] = False
    return keep[near] & hole


def _holes_on_vehicles(m: np.ndarray, f: dict[str, np.ndarray], params: DynamicParams, scale: float) -> np.ndarray:
    """(H, W) bool: the depth holes that the mask ``m``'s vehicles enclose (:func:`_enclosed`: a dark body's holes)
    and that stand in the height band there.

    A hole has no depth of its own: it is placed at the depth of the nearest observed mask pixel, where it must not
    lie below the floor. ``scale``: the fields' pixel in the paper's 1280-wide pixels. A hole that only touches the
    mask does not join: above a roof it is the sensor's range edge, and beside a car the far wall; the glass's holes
    joined the mask as it grew (:func:`_core`).
    """
    m = m & f["valid"]
    px = np.flatnonzero(m)
    enclosed = _enclosed(~f["valid"], m, params.hole_enclosed, int(round(params.hole_neck_px * scale)))
    if not len(px) or not enclosed.any():
        return np.zeros(m.shape, bool)
    _, nearest = cv2.distanceTransformWithLabels((~m).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_5,
                                                 labelType=cv2.DIST_LABEL_PIXEL)
    at = np.flatnonzero(enclosed)
    rise, depth = f["rise"].reshape(-1), f["depth"].reshape(-1)
    z = rise[at] * depth[px[nearest.reshape(-1)[at] - 1]] + f["eye_z"]  # the labels number m's pixels from 1
    out = np.zeros(m.size, bool)
    out[at] = (z <= params.height_m[1]) & (z >= 0)
    return out.reshape(m.shape)


def _down_to_the_floor(m: np.ndarray, f: dict[str, np.ndarray], contact_m: float) -> np.ndarray:
    """(H, W) bool: the pixels below the mask ``m`` in each column that, placed at the depth of the lowest observed mask
    pixel above them, are still ``contact_m`` or more above the floor, and are not the floor by their own depth: a car
    stands on the floor, and its lowest centimetres (wheels, sills) agree with the floor's depth too well to be
    inconsistent with it, but not with its height."""
    H, W = m.shape
    rows = np.arange(H, dtype=np.int32)[:, None]
    last = np.maximum.accumulate(np.where(m & f["valid"], rows, np.int32(-1)), axis=0)  # the lowest observed above
    d = np.take(f["depth"], np.maximum(last, 0) * W + np.arange(W, dtype=np.int32))
    off = ~f["valid"] | (f["rise"] * f["depth"] + f["eye_z"] >= contact_m)  # the floor itself is not the car
    return (last >= 0) & ~m & off & (f["rise"] * d + f["eye_z"] >= contact_m)


def _core(f: dict[str, np.ndarray], params: DynamicParams, scale: float) -> np.ndarray:
    """The core rule on fields whose pixels are ``1 / scale`` of the paper's 1280-wide ones."""
    low = f["inconsistent"] & (f["z"] >= params.grow_floor_m) & (f["z"] <= params.height_m[1])
    core = f["inconsistent"] & f["height"]
    min_px = max(4, int(params.min_blob_px * scale * scale))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(core.astype(np.uint8), connectivity=8)
    big = np.zeros(n, bool)
    big[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_px
    core = big[labels]
    g = int(round(params.glass_px * scale))
    if g > 0:  # a car's glass returns sparse points at the car's depth: the holes between them are the car's
        near = cv2.dilate(low.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * g + 1,) * 2))
        low = low | (near.astype(bool) & ~f["valid"])
    m = _grow(core, low)
    m = _grow(m, _holes_on_vehicles(m, f, params, scale))  # depth holes (dark car bodies) the mask encloses
    m = m | _down_to_the_floor(m, f, params.contact_m)
    c = max(3, int(round(31 * scale)) | 1)
    m = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (c, c)))
    return m.astype(bool)

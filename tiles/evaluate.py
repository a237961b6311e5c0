"""Evaluation: the twin rendered at the held-out poses against the sim's GT static views.

Protocol (the same for every configuration and baseline): a pixel counts where the GT view has a surface within the
sensor's 20 m and the twin shows an observed sample there; the twin's image is brought to the GT's reference
exposure by one least-squares gain per colour channel over those pixels (the GT is the static scene under the lot's
own lighting at a fixed reference exposure; the twin's exposure is whatever its frames averaged to); PSNR over those
pixels (0..255), SSIM (Gaussian window 11, sigma 1.5, Wang et al. 2004) averaged over them. Completeness is the share
of the GT pixels where the twin shows an observed colour on the right surface: its depth within 0.15 m + 3 % of the
GT's (a depth-fusion mesh that kept a parked car shows the car, not the floor the GT has there);
``completeness_below_ceiling`` leaves out the GT's ceiling pixels; ``..._seen`` counts the fallback tier's colours too,
``..._shown`` the inferred ones as well (everything but the bare prior). Vehicle residue
(``vehicle_residue``, from ``reconstruct``): of the observed floor texels inside the footprints of cars that stood
there (``gt/scene.json``), the share that took most of their fused weight from GT vehicle pixels
(``parkingtwin/eval/residue.py``); ``..._spaces`` and ``..._lanes`` the same share of the observed floor texels
inside the map's parking spaces and outside them, ``..._fallback`` each for the fallback tier.
``vehicle_residue_colour``: of the rendered floor pixels in those footprints, the share whose colour differs from
every GT pixel of its 3 x 3 neighbourhood by more than 30 (0..255); many of the sim's cars are as grey as the
floor, which it cannot see. ``vehicle_weight_share``: the share of all fused colour weight that came from GT
vehicle pixels. LPIPS is not computed (its weights would need a download).
"""

from __future__ import annotations

import json
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import psutil
import shapely
from scipy.spatial import cKDTree

from parkingtwin.camera import Intrinsics, pixel_rays, ray_directions
from parkingtwin.datasets import IcparkDataset, check_pose
from parkingtwin.errors import InputError
from parkingtwin.eval.metrics import PsnrSum, ssim_map, vehicle_residue
from parkingtwin.eval.occupancy import occupancy_scores
from parkingtwin.eval.residue import vehicle_footprints
from parkingtwin.fusion import ColourMode
from parkingtwin.geometry import Surface
from parkingtwin.params import GeometryParams
from parkingtwin.seams import SeamParams
from parkingtwin.texels import TexelState

from .bake import BakeOptions, bake_tile
from .reconstruct import check_dataset_store
from .store import TileStore

__all__ = ["MeshRenderer", "TwinRenderer", "evaluate", "held_out_view"]


class TwinRenderer:
    """Renders the twin's colours (baked from the committed states; walls without seam smoothing) at any pose."""

    def __init__(self, store: TileStore, mode: ColourMode = ColourMode.C, seams: bool = True,
                 cache_tiles: int = 32) -> None:
        from .fuser import SampleIndex

        self.store, self.mode, self.seams, self.cache_tiles = store, mode, seams, cache_tiles
        self.index = SampleIndex(store)
        self.rc = self.index.rc
        self.colours: OrderedDict = OrderedDict()

    def _tile(self, k: int) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
        """Tile ``k``'s (colours (M, 3) uint8 as shown, TexelState (M,) uint8) per kind of :class:`SampleIndex`, by
        flat index."""
        c = self.colours.get(k)
        if c is None:
            key = self.rc.keys[k]
            state = self.store.load_state(key)
            options = BakeOptions(self.mode, SeamParams() if self.seams else None)
            baked = bake_tile(self.store, key, state, options=options)
            flat = lambda t: (np.ascontiguousarray(t.image[::-1]).reshape(-1, 3),  # noqa: E731  (rows back to +y)
                              t.state.reshape(-1))
            ceiling = baked.textures.get(Surface.CEILING)
            ceiling = flat(ceiling) if ceiling is not None else (np.zeros((1, 3), np.uint8), np.zeros(1, np.uint8))
            c = (flat(baked.textures[Surface.FLOOR]), (baked.wall_rgb, baked.wall_state), ceiling)
            self.colours[k] = c
            while len(self.colours) > self.cache_tiles:
                self.colours.popitem(last=False)
        return c

    def render(self, K: Intrinsics, T_wc: np.ndarray, stride: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(H, W, 3) uint8 image, (H, W) covered (an observed sample: the observed tier), (H, W) z-depth of the model;
        the model's depth by the strided cast fusion uses (``stride`` 1: every pixel cast)."""
        img, state, depth = self.render_states(K, T_wc, stride)
        return img, state == TexelState.OBSERVED, depth

    def render_states(self, K: Intrinsics, T_wc: np.ndarray,
                      stride: int = 4) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As :meth:`render`, with each pixel's (H, W) uint8 :class:`TexelState` for ``covered``."""
        r = self.rc.render(K, T_wc, stride)
        face = r["face"].reshape(-1)
        img = np.zeros((len(face), 3), np.uint8)
        state = np.zeros(len(face), np.uint8)
        # the faces that carry samples, by the same tables fusion uses (face -1: no hit)
        ok = np.flatnonzero((face >= 0) & (self.index.kind >= 0)[np.maximum(face, 0)])
        P = r["eye"] + ray_directions(K, T_wc)[ok] * r["depth"].reshape(-1)[ok, None]
        tile, flat, kind = self.index(P, face[ok])
        group = tile.astype(np.int64) * 3 + kind  # each (tile, kind)'s pixels as one run
        order = np.argsort(group, kind="stable")
        cuts = np.r_[0, np.flatnonzero(np.diff(group[order])) + 1, len(order)]
        for a, b in zip(cuts[:-1], cuts[1:], strict=False):
            run = order[a:b]
            t, k = divmod(int(group[run[0]]), 3)
            colour, states = self._tile(t)[k]
            img[ok[run]], state[ok[run]] = colour[flat[run]], states[flat[run]]
        return img.reshape(K.height, K.width, 3), state.reshape(K.height, K.width), r["depth"]


class MeshRenderer:
    """Renders a vertex-coloured mesh (the depth-fusion baseline) by ray casting, colours interpolated
    barycentrically."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, colours: np.ndarray) -> None:
        import open3d as o3d

        self.o3d = o3d
        self.faces, self.colours = faces, colours.astype(np.float32)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))

    def render(self, K: Intrinsics, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        o, d = pixel_rays(K, T_wc)
        hit = self.scene.cast_rays(self.o3d.core.Tensor(np.concatenate([o, d], 1)))
        t = hit["t_hit"].numpy()
        ok = np.isfinite(t)
        prim = hit["primitive_ids"].numpy().astype(np.int64)[ok]
        uv = hit["primitive_uvs"].numpy()[ok]
        f = self.faces[prim]
        c = (
            (1 - uv.sum(1, keepdims=True)) * self.colours[f[:, 0]]
            + uv[:, :1] * self.colours[f[:, 1]]
            + uv[:, 1:] * self.colours[f[:, 2]]
        )
        img = np.zeros((len(t), 3), np.uint8)
        img[ok] = np.clip(c + 0.5, 0, 255).astype(np.uint8)
        depth = np.where(ok, t, 0).reshape(K.height, K.width).astype(np.float32)
        return img.reshape(K.height, K.width, 3), ok.reshape(K.height, K.width), depth


def _route_coverage(store: TileStore, ds: IcparkDataset, spaces: dict[str, dict], corridor_m: float = 8.0) -> dict:
    """The spaces along the route (centre within ``corridor_m`` of a camera position: the aisle and a space's
    length) and the share of them the tracker observed."""
    cams = np.array([ds.pose(i)[:2, 3] for i in range(len(ds))])
    plan = store.spaces()
    ids = [sp["id"] for sp in plan]
    centres = np.array([np.asarray(sp["polygon"], float)[:, :2].mean(0) for sp in plan])
    if not len(cams) or not len(centres):
        return {"occupancy_along_route": 0, "occupancy_observed_along_route": None}
    d = cKDTree(cams).query(centres)[0]
    along = [i for i, di in zip(ids, d, strict=False) if di <= corridor_m]
    seen = sum(spaces.get(i, {}).get("state", "unknown") != "unknown" for i in along)
    return {"occupancy_along_route": len(along),
            "occupancy_observed_along_route": round(seen / len(along), 4) if along else None}


@dataclass
class _Scores:
    """Sums over the held-out views: pixels valid (GT depth within 20 m), shown, right (at the GT's depth), below the
    ceiling; the gain-aligned colours for PSNR, SSIM per view, colour residue under cars."""

    valid: int = 0
    shown: int = 0
    right: int = 0
    below: int = 0
    right_below: int = 0
    residue: float = 0.0
    occluded: int = 0
    seen_below: int = 0  # right and below the ceiling, of either tier
    shown_below: int = 0  # ... of either tier or inferred

    def __post_init__(self) -> None:
        self.colours = PsnrSum()
        self.ssims: list[float] = []

    def figures(self) -> dict:
        return {"psnr": round(self.colours.psnr(), 3),
                "ssim": round(float(np.mean(self.ssims)) if self.ssims else 0.0, 4),
                "completeness": round(self.right / max(self.valid, 1), 4),
                "completeness_below_ceiling": round(self.right_below / max(self.below, 1), 4),
                "completeness_below_ceiling_seen": round(self.seen_below / max(self.below, 1), 4),
                "completeness_below_ceiling_shown": round(self.shown_below / max(self.below, 1), 4),
                "shown": round(self.shown / max(self.valid, 1), 4),
                "vehicle_residue_colour": round(self.residue / self.occluded, 4) if self.occluded else None,
                "occluded_floor_px": self.occluded}


def _under_cars(feet, use: np.ndarray, o: np.ndarray, d: np.ndarray, model_depth: np.ndarray) -> np.ndarray:
    """(H, W) bool: the floor pixels shown where a car stood (``feet``: the cars' footprints)."""
    px = np.flatnonzero(use.reshape(-1))
    P = o[px] + d[px] * model_depth.reshape(-1)[px, None]
    px = px[np.abs(P[:, 2]) < 0.01]
    P = o[px] + d[px] * model_depth.reshape(-1)[px, None]
    under = np.zeros(use.size, bool)
    under[px[shapely.contains_xy(feet, P[:, 0], P[:, 1])]] = True
    return under.reshape(use.shape)


def _score_view(sc: _Scores, ds: IcparkDataset, T: np.ndarray, gt: np.ndarray, gd: np.ndarray, renderer,
                storey: float, feet) -> tuple[np.ndarray, np.ndarray] | None:
    """Add one held-out view (gt: (H, W, 3) uint8, gd: (H, W) float32 metres) to ``sc``; returns the twin's aligned
    image and the pixels it shows, or None where it shows none."""
    states = getattr(renderer, "render_states", None)
    if states is not None:
        img, state, model_depth = states(ds.K, T)
        cov = state == TexelState.OBSERVED
    else:
        img, cov, model_depth = renderer.render(ds.K, T)
        state = cov.astype(np.uint8) * np.uint8(TexelState.OBSERVED)
    valid = (gd > 0) & (gd < 20.0)
    use = valid & cov
    o, d = pixel_rays(ds.K, T)
    below = valid & ((o[:, 2] + d[:, 2] * gd.reshape(-1)).reshape(gd.shape) < storey - 0.05)
    at_depth = valid & (np.abs(model_depth - gd) < 0.15 + 0.03 * gd)
    right = use & at_depth
    seen = (state == TexelState.OBSERVED) | (state == TexelState.FALLBACK)
    sc.seen_below += int((at_depth & below & seen).sum())
    sc.shown_below += int((at_depth & below & (state != TexelState.PRIOR)).sum())
    sc.valid, sc.below, sc.shown = sc.valid + int(valid.sum()), sc.below + int(below.sum()), sc.shown + int(use.sum())
    sc.right, sc.right_below = sc.right + int(right.sum()), sc.right_below + int((right & below).sum())
    if not use.any():
        return None
    a, b = img[use].astype(np.float64), gt[use].astype(np.float64)
    gain = (a * b).sum(0) / np.maximum((a * a).sum(0), 1e-9)
    aligned = gt.copy()
    aligned[use] = np.clip(a * gain, 0, 255).astype(np.uint8)
    sc.colours.add(aligned[use], gt[use])
    sc.ssims.append(float(ssim_map(aligned, gt)[use].mean()))
    if feet is not None:
        r, n = vehicle_residue(aligned, gt, _under_cars(feet, use, o, d, model_depth))
        sc.residue, sc.occluded = sc.residue + r, sc.occluded + n
    return aligned, use


def held_out_view(dataset: str | Path, ds: IcparkDataset, pose: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A held-out view's ``T_wc`` (4, 4), GT image (H, W, 3) uint8 and GT depth (H, W) float32 metres."""
    T = ds.first @ check_pose(np.loadtxt(pose), str(pose))
    gt = np.ascontiguousarray(cv2.imread(str(Path(dataset) / "eval" / "static" / f"{pose.stem}.png"))[:, :, ::-1])
    raw = cv2.imread(str(Path(dataset) / "eval" / "depth" / f"{pose.stem}.png"), cv2.IMREAD_UNCHANGED)
    return T, gt, raw.astype(np.float32) / 1000


def _occupancy_figures(store: TileStore | None, ds: IcparkDataset, scene: dict | None) -> dict:
    if store is None or scene is None:
        return {}
    spaces, changes = store.read_occupancy()
    if not spaces:
        return {}
    history = store.root["occupancy"].attrs.get("history") if "occupancy" in store.root else None
    return {**occupancy_scores(scene, spaces, changes, history), **_route_coverage(store, ds, spaces)}


def evaluate(dataset: str | Path, store: TileStore | None = None, mode: ColourMode | None = None,
             seams: bool | None = None, out_dir: str | Path | None = None, renderer=None, vertices: int | None = None,
             faces: int | None = None) -> dict:
    """Figures of the twin in ``store`` (or of any ``renderer``, e.g. a :class:`MeshRenderer`) against the dataset's
    held-out views (see the module's protocol)."""
    t0 = time.perf_counter()
    ds = IcparkDataset(dataset)
    if store is not None:
        check_dataset_store(dataset, ds, store)
    poses = sorted((Path(dataset) / "eval" / "pose").glob("*.txt"))
    if not poses:
        raise InputError(Path(dataset) / "eval" / "pose", "no held-out views to score against",
                         "a sim sequence of more than 5 frames has them (parkingtwin sim --frames N)")
    rec = store.attrs.get("reconstruct", {}) if store is not None else {}
    if renderer is None:
        mode = ColourMode.of(mode or rec.get("config", "C"))
        seams = (mode is ColourMode.C) if seams is None else seams
        renderer = TwinRenderer(store, mode, seams)
        g = store.root["geometry"]
        vertices, faces = int(g["vertices"].shape[0]), int(g["faces"].shape[0])
    storey = (store.geometry.storey_height_m if store is not None
              else GeometryParams().storey_height_m)
    scene_path = Path(dataset) / "gt" / "scene.json"
    scene = json.loads(scene_path.read_text()) if scene_path.exists() else None
    feet = vehicle_footprints(scene) if scene is not None else None
    sc = _Scores()
    for k, p in enumerate(poses):
        T, gt, gd = held_out_view(dataset, ds, p)
        shown = _score_view(sc, ds, T, gt, gd, renderer, storey, feet)
        if shown is not None and out_dir is not None and k < 8:
            Path(out_dir).mkdir(parents=True, exist_ok=True)
            view = np.concatenate([gt, np.where(shown[1][..., None], shown[0], 0)], 1)
            cv2.imwrite(str(Path(out_dir) / f"eval_{p.stem}.png"), view[:, :, ::-1])
    return {**_occupancy_figures(store, ds, scene), **sc.figures(), "mask_iou": rec.get("mask_iou"),
            "vehicle_weight_share": rec.get("vehicle_weight_share"),
            **{k: v for k, v in rec.items() if k.startswith("vehicle_residue")},
            "lpips": None, "vertices": vertices, "faces": faces, "views": len(poses), "mode": mode, "seams": seams,
            "seconds": round(time.perf_counter() - t0, 2),
            "peak_rss_mb": round(psutil.Process().memory_info().rss / 2**20, 1)}

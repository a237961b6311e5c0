"""``parkingtwin paper-tables``: the paper's three tables, measured on a dataset, with the paper's figures beside ours.

Table 1: ours (Cfg C) against a blind baseline (the same fusion without the vehicle filter). Table 2: depth fusion
(Open3D VoxelBlockGrid, 5 cm, colour, the same frames) against the OSM prior. Table 3: Cfg A (sRGB average), B (LAB
average), C (LAB with power-flattened L* and seams). The paper's figures we have are those of ../shared/DESIGN.md;
where it gives none, the cell says so.
"""

from __future__ import annotations

import json
import shutil
import time
import warnings
from pathlib import Path

import numpy as np

from parkingtwin.datasets import IcparkDataset
from parkingtwin.depth_fusion import fuse_in_clean_process
from parkingtwin.fusion import ColourMode
from parkingtwin.params import Params

from .build import build_geometry, export_store
from .evaluate import MeshRenderer, evaluate
from .glb_view import GlbRenderer, score_as_seen
from .reconstruct import FuseRun, reconstruct
from .store import TileStore

__all__ = ["paper_tables"]

PAPER = {"psnr": 30.1, "ssim": 0.87, "lpips": 0.13, "completeness_prior": 1.00, "completeness_fusion": 0.72,
         "vertices_prior": 220_000, "vertices_fusion": 3_290_000, "seconds_prior": 8.0, "seconds_fusion": 333.0}


def _f(x, digits: int = 3) -> str:
    if x is None:
        return "n/a"
    return f"{x:.{digits}f}" if isinstance(x, float) else f"{x:,}" if isinstance(x, int) else str(x)


def _row(*cells) -> str:
    """One markdown table row."""
    return "| " + " | ".join(str(c) for c in cells) + " |\n"


def _table1(r: dict) -> str:
    C, bl = r["C"], r["blind"]
    return ("| | PSNR dB | SSIM | LPIPS | mask IoU | vehicle residue (floor texels) |\n|---|---|---|---|---|---|\n"
            + _row("blind baseline (ours)", _f(bl["psnr"]), _f(bl["ssim"]), "n/a", "n/a", _f(bl["vehicle_residue"], 5))
            + _row("ParkingTwin (ours)", _f(C["psnr"]), _f(C["ssim"]), "n/a", _f(C["mask_iou"]),
                   _f(C["vehicle_residue"], 5))
            + _row("ParkingTwin (paper)", PAPER["psnr"], PAPER["ssim"], PAPER["lpips"], "n/a", "n/a")
            + "\nLPIPS is not computed here (its weights would need a download). The paper's blind-baseline figures "
              "are not in our copy.\n")


def _table2(r: dict) -> str:
    C, fu = r["C"], r["fusion"]

    def ours(name: str, x: dict) -> str:
        return _row(name, _f(x["completeness"]), _f(x["completeness_below_ceiling"]),
                    _f(x["completeness_below_ceiling_shown"]), _f(x["vertices"]), _f(x["faces"]),
                    _f(x["seconds_build"], 1), _f(x["psnr"]), _f(x["ssim"]), _f(x.get("psnr_glb")),
                    _f(x.get("psnr_glb_in_range")), _f(x.get("ssim_glb")))

    return ("| | completeness | below the ceiling | shown below the ceiling | vertices | faces | seconds | PSNR dB | "
            "SSIM | as seen: PSNR whole frame | within 20 m | SSIM |\n" + "|---" * 12 + "|\n"
            + ours("depth fusion (ours: Open3D VoxelBlockGrid, 5 cm, its own process)", fu)
            + ours("OSM prior (ours; seconds: geometry + fusion)", C)
            + _row("depth fusion (paper)", PAPER["completeness_fusion"], "n/a", "n/a", f"{PAPER['vertices_fusion']:,}",
                   "n/a", PAPER["seconds_fusion"], "n/a", "n/a", "n/a", "n/a", "n/a")
            + _row("OSM prior (paper)", PAPER["completeness_prior"], "n/a", "n/a", f"{PAPER['vertices_prior']:,}",
                   "n/a", PAPER["seconds_prior"], "n/a", "n/a", "n/a", "n/a", "n/a")
            + f"\nThe OSM prior's geometry alone took {_f(C['prior_seconds'], 2)} s. Completeness: the share of the GT "
              "views' pixels within 20 m where the twin shows an observed colour at the GT's depth (a kept car does "
              "not count); the column beside it leaves out the GT's ceiling pixels; \"shown\" counts every colour "
              "but the bare prior (the fallback tier's and the inferred ones too). As seen: the exported GLB (ours) "
              "and the fusion mesh rendered at the held-out views, every pixel, no gain (tiles/glb_view.py).\n")


def _table3(r: dict) -> str:
    rows = "".join(_row(name, _f(r[m]["psnr"]), _f(r[m]["ssim"])) for name, m in (
        ("A: sRGB average", "A"), ("B: LAB average", "B"), ("C: LAB, flattened L*, seams", "C")))
    return ("| configuration | PSNR dB | SSIM |\n|---|---|---|\n" + rows
            + "\nThe paper's Table 3 figures are not in our copy.\n")


def _results(dataset: Path, work: Path, params: Params, progress: bool) -> dict:
    """Our twin (A, B, C), the blind baseline and Open3D's depth fusion, each scored by ``evaluate``."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t = time.perf_counter()
        build_geometry(dataset / "map.osm", work / "ours.zarr", params)
        prior_s = time.perf_counter() - t
        build_geometry(dataset / "map.osm", work / "blind.zarr", params)
    ours, blind = TileStore.open(work / "ours.zarr", "r+"), TileStore.open(work / "blind.zarr", "r+")
    rec = reconstruct(dataset, ours, run=FuseRun(progress=progress))
    reconstruct(dataset, blind, run=FuseRun(blind=True, progress=progress))
    r = {m: evaluate(dataset, ours, mode=m) for m in "ABC"}
    r["blind"] = evaluate(dataset, blind, mode=ColourMode.C)
    fused = fuse_in_clean_process(dataset, work / "fusion.npz", progress=progress)
    with np.load(work / "fusion.npz") as m:
        renderer = MeshRenderer(m["vertices"], m["faces"], m["colours"])
    r["fusion"] = evaluate(dataset, renderer=renderer, vertices=fused["vertices"], faces=fused["faces"])
    # the twin and the baseline as a user sees them: the whole frame, no gain (tiles/glb_view.py)
    glb = Path(export_store(ours, work / "ours.glb", mode=ColourMode.C)["path"]).read_bytes()
    r["C"] |= score_as_seen(dataset, GlbRenderer(glb))
    r["fusion"] |= score_as_seen(dataset, renderer)
    r["fusion"]["seconds_build"] = fused["seconds"]
    r["fusion"]["timing"] = fused
    r["C"]["reconstruct"] = rec
    r["C"]["seconds_build"] = round(prior_s + rec["seconds"], 2)
    r["C"]["prior_seconds"] = round(prior_s, 2)
    return r


def paper_tables(dataset: str | Path, out: str | Path, params: Params = Params(), progress: bool = False) -> dict:
    """Run the three comparisons on ``dataset`` and write table1.md, table2.md, table3.md and results.json to
    ``out``."""
    dataset, out = Path(dataset), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    work = out / "stores"
    shutil.rmtree(work, ignore_errors=True)
    r = _results(dataset, work, params, progress)
    ds = IcparkDataset(dataset)
    head = (f"Dataset: `{dataset}` ({len(ds)} frames, {ds.K.width} x {ds.K.height}); "
            "protocol: `tiles/evaluate.py`.\n\n")
    for name, title, table in (("table1.md", "Table 1: ours vs a blind baseline", _table1),
                               ("table2.md", "Table 2: depth fusion vs the OSM prior", _table2),
                               ("table3.md", "Table 3: configurations", _table3)):
        (out / name).write_text(f"# {title}\n\n" + head + table(r))
    (out / "results.json").write_text(json.dumps(r, indent=1))
    return r

"""Benchmark: the twin from frames as a camera records them (no exposure.txt, no vignette.png) beside the calibrated
folder's, on sequences generated for it (parkingtwin/selfcal.py).

    .venv/bin/python benchmarks/bench_selfcal.py --work out/selfcal [--seeds 23 31] [--preset demo]
        [--width 640 --height 360] [--frames N]

Per seed: ``sim`` writes the sequence (kept in WORK for the next run); a raw view of it links every file but the
sim's photometric ones. Each case is reconstructed and evaluated by the CLI in a process of its own, interleaved:

- ``calibrated``: the folder with the sim's exposure.txt and vignette.png (what only a sim gives);
- ``raw``: the same frames without them, self-calibrated (``[exposure]`` defaults);
- ``raw, no estimate``: the same, ``[exposure] estimate = false`` (the project before self-calibration).

Prints per case the protocol's PSNR / SSIM, the twin as seen (the exported GLB, whole frame, within 20 m) without a
gain and after one gain per linear channel for the whole twin, the fusion's milliseconds per frame and, for the
self-calibrated run, the estimated exposures against the sim's (after the reference's offset: the largest error and
the drift from the first to the last tenth of the route) and the vignetting at the corner against the sim's lens.
The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np

_CLI = [sys.executable, "-m", "parkingtwin.cli"]
_CASES = {"calibrated": ("folder", ""), "raw": ("raw", "[dataset]\nphotometric = false\n"),
          "raw, no estimate": ("raw", "[dataset]\nphotometric = false\n[exposure]\nestimate = false\n")}


def cli_json(cmd: list[str]) -> dict:
    """The last line of a CLI command's ``--json`` output."""
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def twin_scores(ev: dict, rec: dict) -> dict:
    """The figures a case reports: ``eval``'s protocol, the GLB as seen without and with one gain, and the fusion's
    milliseconds a frame from ``reconstruct``."""
    keys = ("psnr", "ssim", "psnr_glb_in_range", "ssim_glb", "psnr_glb_in_range_gain", "ssim_glb_gain")
    return {**{k: ev[k] for k in keys}, "fuse_ms": round(1000 / rec["fuse_fps"], 1)}


def summary(args, rows: dict) -> str:
    """The benchmark's last line: one JSON object with the machine, its load, the sequences' preset and size and
    ``rows`` (case -> figures)."""
    return json.dumps({"machine": f"{platform.machine()}, {os.cpu_count()} cpu", "load": os.getloadavg(),
                       "preset": args.preset, "size": [args.width, args.height], "cases": rows})


def sequence_flags(ap: argparse.ArgumentParser) -> None:
    """The flags that say which sequences a benchmark generates: work folder, seeds, preset, size, frames."""
    ap.add_argument("--work", required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[23, 31])
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=360)
    ap.add_argument("--frames", type=int)


def _sequence(work: Path, seed: int, args) -> tuple[Path, Path]:
    """The sim's folder and its raw view (links to every file but exposure.txt and vignette.png)."""
    seq = work / f"seed{seed}"
    if not (seq / "summary.json").exists():
        cmd = [*_CLI, "sim", "--preset", args.preset, "--seed", str(seed), "--out", str(seq), "--json",
               "--width", str(args.width), "--height", str(args.height)]
        cli_json(cmd + (["--frames", str(args.frames)] if args.frames else []))
    raw = work / f"seed{seed}-raw"
    raw.mkdir(exist_ok=True)
    for f in seq.iterdir():
        if f.name not in ("exposure.txt", "vignette.png") and not (raw / f.name).exists():
            (raw / f.name).symlink_to(f.resolve())
    return seq, raw


def _case(work: Path, seq: Path, raw: Path, seed: int, name: str) -> dict:
    which, toml = _CASES[name]
    tag = f"seed{seed}-{name.replace(', ', '-').replace(' ', '-')}"
    params = work / f"{tag}.toml"
    params.write_text(toml)
    store = work / f"{tag}.zarr"
    subprocess.run(["rm", "-rf", str(store)], check=True)
    rec = cli_json([*_CLI, "reconstruct", str(raw if which == "raw" else seq), "--store", str(store), "--params",
                 str(params), "--json", "--out", str(work / f"{tag}.glb")])
    ev = cli_json([*_CLI, "eval", str(seq), "--store", str(store), "--json"])
    out = twin_scores(ev, rec)
    if rec.get("exposure"):
        out |= _exposure_errors(seq, rec["exposure"])
    return out


def _exposure_errors(seq: Path, ex: dict) -> dict:
    """The estimates against the sim's exposure.txt, after the offset of the references."""
    truth = {ln.split()[0]: float(ln.split()[1]) for ln in (seq / "exposure.txt").read_text().splitlines()
             if ln and not ln.startswith("#")}
    names = sorted(ex["ev"])
    err = np.array([ex["ev"][n] - truth[n] for n in names])
    err -= err[0]
    tenth = max(1, len(err) // 10)
    return {"ev_max_error": round(float(np.abs(err - np.median(err)).max()), 4),
            "ev_drift": round(float(np.median(err[-tenth:]) - np.median(err[:tenth])), 4),
            "vignette_corner": ex["vignette_corner"], "frames_held": ex["held"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    sequence_flags(ap)
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    from parkingtwin.sim.lighting import LightParams  # the sim's lens, for the figure only

    lens = 1.0 - LightParams().vignette  # its fall-off at the corner (parkingtwin/sim/render.py)
    rows = {}
    for seed in args.seeds:
        seq, raw = _sequence(work, seed, args)
        for name in _CASES:
            rows[f"seed {seed}, {name}"] = r = _case(work, seq, raw, seed, name)
            print(f"seed {seed:3d} {name:17s} protocol {r['psnr']:6.2f} dB {r['ssim']:.4f} | as seen "
                  f"{r['psnr_glb_in_range']:6.2f} dB {r['ssim_glb']:.4f} | one gain {r['psnr_glb_in_range_gain']:6.2f}"
                  f" dB {r['ssim_glb_gain']:.4f} | fuse {r['fuse_ms']:5.1f} ms"
                  + (f" | ev error max {r['ev_max_error']:.3f}, drift {r['ev_drift']:+.3f} | vignette corner "
                     f"{r['vignette_corner']:.3f} (lens {lens:.3f})" if "ev_drift" in r else ""), flush=True)
    print(summary(args, rows))


if __name__ == "__main__":
    main()

"""Benchmark: the twin from a robot's drifting odometry, registered to the map (parkingtwin/registration.py), beside
the twin at the sim's exact poses, on sequences generated for it.

    .venv/bin/python benchmarks/bench_drift.py --work out/drift [--seeds 23 31] [--preset demo]
        [--width 640 --height 360] [--frames N]

Per seed the sim writes the sequence twice, with visual-inertial-like and with wheel odometry (``sim --pose-noise
vio`` / ``wheel``: the same frames, only the pose files differ; the true poses in gt/pose); views of it link every
file but the poses (the exact case: pose/ is gt/pose) or the sim's photometric files (the raw case). Each case is
reconstructed and evaluated by the CLI in a process of its own:

- ``exact``: the sim's true poses, registration off (what only a sim gives);
- ``vio, as given`` / ``vio, registered``: the drifting odometry, registration off / on (the default);
- ``wheel, registered``;
- ``exact, registered``: what registration costs where the poses were right;
- ``raw + vio, registered``: no exposure files and drifting poses, as a robot records.

Prints per case the protocol's PSNR / SSIM, the twin as seen (the exported GLB, whole frame, within 20 m) without a
gain and after one gain per channel, the fusion's milliseconds a frame, and the trajectory's error against gt/pose
(ATE, root mean square of the position error) of the odometry and of the poses fused at. The last line is one JSON
object.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np
from bench_selfcal import cli_json, sequence_flags, summary, twin_scores  # the same CLI runs and scores

_CLI = [sys.executable, "-m", "parkingtwin.cli"]
_OFF = "[registration]\nenabled = false\n"
_RAW = "[dataset]\nphotometric = false\n"
# case: (sequence's odometry, view, parameters)
_CASES = {"exact": ("vio", "exact", _OFF), "vio, as given": ("vio", "folder", _OFF),
          "vio, registered": ("vio", "folder", ""), "wheel, registered": ("wheel", "folder", ""),
          "exact, registered": ("vio", "exact", ""), "raw + vio, registered": ("vio", "raw", _RAW)}


def _view(seq: Path, name: str, leave: set[str], links: dict[str, Path]) -> Path:
    """A folder beside ``seq`` linking its files but those in ``leave``, and ``links`` (name -> target) instead."""
    view = seq.parent / f"{seq.name}-{name}"
    view.mkdir(exist_ok=True)
    for f in seq.iterdir():
        if f.name not in leave and not (view / f.name).exists():
            (view / f.name).symlink_to(f.resolve())
    for n, target in links.items():
        if not (view / n).exists():
            (view / n).symlink_to(target.resolve())
    return view


def _sequences(work: Path, seed: int, args, drifts: tuple[str, ...] = ("vio", "wheel")) -> dict[str, Path]:
    """The sim's folder per odometry model ``drifts`` (vio first) and the views of the vio one: exact poses, raw
    frames."""
    out = {}
    for drift in drifts:
        seq = work / f"seed{seed}-{drift}"
        if not (seq / "summary.json").exists():
            cmd = [*_CLI, "sim", "--preset", args.preset, "--seed", str(seed), "--out", str(seq), "--json",
                   "--width", str(args.width), "--height", str(args.height), "--pose-noise", drift]
            cli_json(cmd + (["--frames", str(args.frames)] if args.frames else []))
        out[drift] = seq
    vio = out["vio"]
    out["exact"] = _view(vio, "exact", {"pose"}, {"pose": vio / "gt" / "pose"})
    out["raw"] = _view(vio, "raw", {"exposure.txt", "vignette.png"}, {})
    return out


def _ate(seq: Path, positions: dict[str, list] | None) -> tuple[float, float | None]:
    """The root-mean-square position error (m) of the odometry in ``seq`` and of ``positions`` (name -> xyz)."""
    first = np.loadtxt(seq / "first_pose_osm.txt")
    names = sorted((p.stem for p in (seq / "pose").glob("*.txt")), key=int)
    true = np.array([(first @ np.loadtxt(seq / "gt" / "pose" / f"{n}.txt"))[:3, 3] for n in names])
    odom = np.array([(first @ np.loadtxt(seq / "pose" / f"{n}.txt"))[:3, 3] for n in names])

    def rms(e: np.ndarray) -> float:
        return round(float(np.sqrt((np.linalg.norm(e, axis=1) ** 2).mean())), 4)

    fused = rms(np.array([positions[n] for n in names]) - true) if positions else None
    return rms(odom - true), fused


def _case(work: Path, seqs: dict[str, Path], seed: int, name: str) -> dict:
    drift, view, toml = _CASES[name]
    seq = seqs[drift] if view == "folder" else seqs[view]
    tag = f"seed{seed}-{name.replace(', ', '-').replace(' + ', '-').replace(' ', '-')}"
    params = work / f"{tag}.toml"
    params.write_text(toml)
    store = work / f"{tag}.zarr"
    subprocess.run(["rm", "-rf", str(store)], check=True)
    rec = cli_json([*_CLI, "reconstruct", str(seq), "--store", str(store), "--params", str(params), "--json",
                 "--out", str(work / f"{tag}.glb")])
    ev = cli_json([*_CLI, "eval", str(seqs[drift]), "--store", str(store), "--json"])
    reg = rec.get("registration")
    odom, fused = _ate(seq, {n: f["xyz"] for n, f in reg["frames"].items()} if reg else None)
    return {**twin_scores(ev, rec), "ate_odometry_m": odom, "ate_fused_m": fused if reg else odom,
            "registration": {k: v for k, v in reg.items() if k != "frames"} if reg else None}


def main() -> None:
    ap = argparse.ArgumentParser()
    sequence_flags(ap)
    ap.add_argument("--cases", nargs="+", default=list(_CASES), choices=list(_CASES), metavar="CASE")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    rows = {}
    for seed in args.seeds:
        seqs = _sequences(work, seed, args, tuple(dict.fromkeys(["vio"] + [_CASES[c][0] for c in args.cases])))
        for name in args.cases:
            rows[f"seed {seed}, {name}"] = r = _case(work, seqs, seed, name)
            print(f"seed {seed:3d} {name:22s} protocol {r['psnr']:6.2f} dB {r['ssim']:.4f} | as seen "
                  f"{r['psnr_glb_in_range']:6.2f} dB {r['ssim_glb']:.4f} | one gain {r['psnr_glb_in_range_gain']:6.2f}"
                  f" dB {r['ssim_glb_gain']:.4f} | fuse {r['fuse_ms']:5.1f} ms | ATE odometry "
                  f"{r['ate_odometry_m']:.4f} m, fused at {r['ate_fused_m']:.4f} m", flush=True)
    print(summary(args, rows))


if __name__ == "__main__":
    main()

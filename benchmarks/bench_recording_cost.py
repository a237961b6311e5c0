"""Benchmark: what self-calibration and registration add to a frame's fusion (parkingtwin/selfcal.py,
parkingtwin/registration.py), each case reconstructed by the CLI in a process of its own, interleaved over rounds.

    .venv/bin/python benchmarks/bench_recording_cost.py --work out/drift [--seeds 47] [--rounds 3]
        [--preset demo] [--width 640 --height 360] [--frames N]

Per seed, the sequence with visual-inertial drift that ``bench_drift.py`` generates (kept in WORK; generated when
absent), fused four ways:

- ``fusion``: registration off, the sim's exposure files used (the cost both are measured against);
- ``calibration``: registration off, the exposure files not used (``[dataset] photometric = false``);
- ``registration``: registration on, the exposure files used;
- ``both``: registration on, the exposure files not used (a real robot's recording).

Prints per case the fusion's milliseconds a frame (``reconstruct``'s ``fuse_fps``: mask, registration, calibration
and fusion, not decoding) as the median over the rounds with its range, what it adds to ``fusion`` in milliseconds
and as a share, the time of the steps themselves (``register_ms`` + ``calibrate_ms``) and their share of
``fusion``'s, and with registration the fit's mean iterations and casts of the model. The two differ: at the
odometry's poses the vehicle mask works harder (the depth disagrees with the model more), so registering makes the
rest of the frame cheaper. Load on a 2-core machine
moves single runs by several times: read the medians, and the load printed beside them. The last line is one JSON
object.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_drift import _sequences  # noqa: E402
from bench_selfcal import _CLI, cli_json, sequence_flags, summary  # noqa: E402

_OFF, _RAW = "[registration]\nenabled = false\n", "[dataset]\nphotometric = false\n"
_CASES = {"fusion": _OFF, "calibration": _OFF + _RAW, "registration": "", "both": _RAW}


def _run(work: Path, seq: Path, seed: int, name: str) -> dict:
    """One reconstruct of case ``name``: its fusion ms a frame and the registration's iterations and casts."""
    tag = f"cost-seed{seed}-{name}"
    params = work / f"{tag}.toml"
    params.write_text(_CASES[name])
    store = work / f"{tag}.zarr"
    subprocess.run(["rm", "-rf", str(store)], check=True)
    rec = cli_json([*_CLI, "reconstruct", str(seq), "--store", str(store), "--params", str(params), "--json"])
    subprocess.run(["rm", "-rf", str(store)], check=True)
    reg = rec.get("registration") or {}
    return {"fuse_ms": 1000 / rec["fuse_fps"], "register_ms": rec["register_ms"], "calibrate_ms": rec["calibrate_ms"],
            "iterations": reg.get("iterations_mean"),
            "casts": reg.get("casts_mean"), "load": os.getloadavg()[0]}


def _rows(runs: dict[str, list[dict]]) -> dict:
    """Per case: the median fusion ms and its range, what it adds to ``fusion``, the fit's iterations and casts."""
    base = float(np.median([r["fuse_ms"] for r in runs["fusion"]]))
    rows = {}
    for name, got in runs.items():
        ms = [r["fuse_ms"] for r in got]
        med = float(np.median(ms))
        steps = float(np.median([r["register_ms"] + r["calibrate_ms"] for r in got]))
        rows[name] = {"fuse_ms": round(med, 1), "range_ms": [round(min(ms), 1), round(max(ms), 1)],
                      "adds_ms": round(med - base, 1), "adds_share": round((med - base) / base, 3),
                      "steps_ms": round(steps, 1), "steps_share": round(steps / base, 3),
                      "iterations": got[0]["iterations"], "casts": got[0]["casts"],
                      "load": [round(min(r["load"] for r in got), 2), round(max(r["load"] for r in got), 2)]}
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    sequence_flags(ap)
    ap.set_defaults(seeds=[47])
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    rows = {}
    for seed in args.seeds:
        seq = _sequences(work, seed, args, ("vio",))["vio"]
        runs: dict[str, list[dict]] = {name: [] for name in _CASES}
        for _ in range(args.rounds):
            for name in _CASES:
                runs[name].append(_run(work, seq, seed, name))
        for name, r in _rows(runs).items():
            rows[f"seed {seed}, {name}"] = r
            fit = f" | {r['iterations']} iterations, {r['casts']} casts" if r["iterations"] is not None else ""
            print(f"seed {seed:3d} {name:12s} fuse {r['fuse_ms']:5.1f} ms ({r['range_ms'][0]}-{r['range_ms'][1]}) "
                  f"| adds {r['adds_ms']:5.1f} ms, {100 * r['adds_share']:5.1f} % | its steps {r['steps_ms']:4.1f} ms, "
                  f"{100 * r['steps_share']:5.1f} %{fit} | load {r['load']}", flush=True)
    print(summary(args, rows))


if __name__ == "__main__":
    main()

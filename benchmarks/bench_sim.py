"""Benchmark: synthetic sequence generation speed at 1280 x 720 (and the difficulty figures of what it made).

    .venv/bin/python benchmarks/bench_sim.py [--preset demo] [--frames 60] [--width 1280 --height 720]
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import tempfile
from pathlib import Path

import psutil

from parkingtwin.sim import SimOptions, generate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="demo")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp())
    try:
        s = generate(args.preset, tmp / "ds", seed=0, frames=args.frames,
                     options=SimOptions(width=args.width, height=args.height))
        s.pop("contact_sheet")
        s["benchmark"] = "sim"
        s["machine"] = (
            f"{platform.machine()} {psutil.cpu_count()} cores, {round(psutil.virtual_memory().total / 2**30)} GiB"
        )
        print(json.dumps(s))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()

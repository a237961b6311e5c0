"""The whole floor as a user gets it: ``parkingtwin assemble`` of a store (seconds, GLB bytes, tiles), then the same
store served by a worker and a dashboard gateway and opened in headless Chromium, timed until the 3D view has loaded
every baked tile, and the assembled floor shown in that view in their place.

    .venv/bin/python benchmarks/bench_floor_view.py STORE [--out out/floor-view]

STORE is left as it is apart from baking its dirty tiles first (``parkingtwin bake``), as a worker would have. Writes
``floor.glb``, ``dashboard.png`` and ``dashboard-floor.png`` to ``--out``; prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from parkingtwin.service.session import free_port, wait_ready

PY = [sys.executable, "-m", "parkingtwin.cli"]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def _json(cmd: list[str]) -> dict:
    out = subprocess.run([*PY, *cmd, "--json"], capture_output=True, text=True, env=ENV, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def view(store: Path, shot: Path, floor: Path, timeout_s: float = 300) -> dict:
    """Worker + gateway + Chromium; seconds until every baked tile is in the 3D view, then the assembled ``floor``
    GLB shown in the same view in their place."""
    from playwright.sync_api import sync_playwright

    ep = f"tcp/127.0.0.1:{free_port()}"
    worker = subprocess.Popen([*PY, "worker", "--store", str(store), "--listen", ep, "--device", "cpu", "--json"],
                              stdout=subprocess.PIPE, text=True, env=ENV)
    gateway = None
    try:
        wait_ready(worker, 120)
        gateway = subprocess.Popen([*PY, "dashboard", "--port", "0", "--connect", ep, "--json"],
                                   stdout=subprocess.PIPE, text=True, env=ENV)
        url = wait_ready(gateway, 120)["url"]
        with urllib.request.urlopen(url + "api/manifest", timeout=60) as r:
            n = sum(1 for e in json.loads(r.read())["tiles"].values() if e["baked"])
        chromium = shutil.which("chromium") or shutil.which("chromium-browser")
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium, args=["--no-sandbox", "--use-angle=swiftshader",
                                                                        "--enable-unsafe-swiftshader"])
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            t0 = time.perf_counter()
            page.goto(url)
            page.wait_for_function(f"Object.keys(window.dashboard.loaded3d || {{}}).length >= {n}",
                                   timeout=timeout_s * 1000)
            seconds = time.perf_counter() - t0
            page.wait_for_timeout(1000)  # one more frame drawn after the last tile
            page.screenshot(path=str(shot), full_page=True)
            body = floor.read_bytes()
            page.route(
                "**/assembled-floor.glb", lambda route: route.fulfill(body=body, content_type="model/gltf-binary")
            )
            t0 = time.perf_counter()
            triangles = page.evaluate("url => window.dashboard.showFloor(url)", url + "assembled-floor.glb")
            floor_s = time.perf_counter() - t0
            page.wait_for_timeout(1000)
            floor_shot = shot.with_name(shot.stem + "-floor.png")
            page.screenshot(path=str(floor_shot), full_page=True)
            browser.close()
        return {"tiles_in_3d_view": n, "seconds_to_load": round(seconds, 2), "floor_triangles_in_3d_view": triangles,
                "floor_seconds_to_load": round(floor_s, 2), "page_errors": errors, "screenshot": str(shot),
                "floor_screenshot": str(floor_shot)}
    finally:
        for proc in (gateway, worker):
            if proc is not None:
                proc.terminate()
                proc.wait(30)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store")
    ap.add_argument("--out", default="out/floor-view")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res = {"store": args.store, "bake": _json(["bake", args.store])}
    res["assemble"] = _json(["assemble", args.store, "--out", str(out / "floor.glb")])
    res["view"] = view(Path(args.store), out / "dashboard.png", out / "floor.glb")
    print(json.dumps(res))


if __name__ == "__main__":
    main()

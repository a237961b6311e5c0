"""The bake's call path: the project files a tile's whole bake (``tiles/build.py:bake_one``) enters, in order, and how
often it goes back into a file it had left (issue 39's measure of how far a reader follows the bake's state).

    .venv/bin/python benchmarks/trace_bake.py [--frames 6] [--list]

A London level-1 store (the data folder's map, PARKINGTWIN_DATA) fused with synthetic frames; the tile with the most
frames is baked once to warm the caches, then again under ``sys.setprofile``. Each project function counts once, at
its first call (a helper called per texel row is one step of the path, not many). Prints the path's files, their
count and the returns, and one JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np

import parkingtwin.service
import parkingtwin.tiles
from parkingtwin.params import MapParams, Params
from parkingtwin.sim.generate import DATA_DIR
from parkingtwin.tiles.build import bake_one, build_geometry
from parkingtwin.tiles.cache import TileCache
from parkingtwin.tiles.synthetic import synthetic_update

# the layers' folders, wherever the package is installed from (the checkout maps tiles/ and service/ into it)
LAYERS = {Path(m.__file__).parent: name for m, name in ((parkingtwin.tiles, "tiles"), (parkingtwin.service, "service"))}
CORE = Path(parkingtwin.__file__).parent


def _name(filename: str) -> str | None:
    """A project file as the checkout names it (tiles/bake.py, parkingtwin/seams.py), or None."""
    path = Path(filename)
    for folder, name in LAYERS.items():
        if path.is_relative_to(folder):
            return f"{name}/{path.relative_to(folder)}"
    return f"parkingtwin/{path.relative_to(CORE)}" if path.is_relative_to(CORE) else None


STORE = ("tiles/store.py", "tiles/store_layout.py", "tiles/store_artefacts.py")


def first_calls(fn) -> tuple[list[tuple[str, str, str | None]], dict[str, int]]:
    """(file, function, the calling project file) of each project function ``fn()`` calls, at its first call; and
    every call into the store's files (:data:`STORE`), counted by the calling file."""
    seen, out, store = set(), [], {}

    def profile(frame, event, _arg):
        code = frame.f_code
        if event != "call":
            return
        name = _name(code.co_filename)
        if name is None:
            return
        caller = frame.f_back
        while caller is not None and _name(caller.f_code.co_filename) is None:
            caller = caller.f_back
        source = None if caller is None else _name(caller.f_code.co_filename)
        if name in STORE and source not in STORE:
            store[source] = store.get(source, 0) + 1
        if code not in seen:
            seen.add(code)
            out.append((name, code.co_qualname, source))

    sys.setprofile(profile)
    try:
        fn()
    finally:
        sys.setprofile(None)
    return out, store


def path_figures(calls: list[tuple[str, str, str | None]]) -> dict:
    """The files the path enters and its calls from one file into another, in order; ``returns``: those calls into
    a file entered before (a call back, as into the store after the bake has left it); ``layer``: the same within
    tiles/ and service/ alone (the core's leaf functions left out)."""
    def figures(keep) -> dict:
        hops = [(c, f) for f, _, c in calls if c is not None and c != f and keep(f) and keep(c)]
        entered, returns = {calls[0][0]}, 0
        for _, f in hops:
            returns += f in entered
            entered.add(f)
        return {"files": len(entered), "calls": len(hops), "returns": returns, "path": hops}

    everything = figures(lambda f: True)
    layer = figures(lambda f: not f.startswith("parkingtwin/"))
    return {"all": everything, "layer": layer, "functions": len(calls)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--list", action="store_true", help="print every function on the path")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        params = dataclasses.replace(Params(), map=MapParams(level="1"))
        store, _, _ = build_geometry(DATA_DIR / "london_multistorey_carpark.osm", Path(tmp) / "t.zarr", params)
        rng = np.random.default_rng(0)
        with TileCache(store) as cache:
            for k in range(args.frames):
                t = k / max(args.frames - 1, 1)
                xy = np.array([5 + t * (store.grid.ni * store.grid.size_m - 10),
                               5 + t * (store.grid.nj * store.grid.size_m - 10)])
                for tile, obs in synthetic_update(store, xy, rng, per_tile=5000).items():
                    cache.fuse(tile, f"r{k % 2}", k, obs)
            tile = max(cache.tiles, key=lambda t: cache.tiles[t].frames)
            state = cache.tiles[tile]
            bake_one(store, tile, state)  # caches warm: what is traced is the bake, not first reads
            calls, store_calls = first_calls(lambda: bake_one(store, tile, state))
    figures = path_figures(calls)
    if args.list:
        for f, name, caller in calls:
            print(f"{f:32s} {name:48s} from {caller}")
    for kind, label in (("all", "every project file"), ("layer", "tiles/ and service/ only")):
        f = figures[kind]
        print(f"{label}: {f['files']} files, {f['calls']} calls across files, {f['returns']} into a file entered "
              f"before")
        print("   " + " ".join(f"{a}->{b}" for a, b in f["path"]))
    print("calls into the store, by calling file: " + ", ".join(f"{k} {v}" for k, v in sorted(store_calls.items())))
    print(json.dumps({k: {x: v for x, v in f.items() if x != "path"} for k, f in figures.items() if k != "functions"}
                     | {"functions": figures["functions"], "store_calls": store_calls}))


if __name__ == "__main__":
    main()

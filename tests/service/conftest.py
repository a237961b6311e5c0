"""Service fixtures: a tiny sim dataset and fresh copies of its static store."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def tiny_ds(tmp_path_factory):
    from parkingtwin.sim import generate

    out = tmp_path_factory.mktemp("svc") / "ds"
    generate("tiny", out, seed=4, frames=30)
    return out


@pytest.fixture(scope="session")
def _tiny_store(tiny_ds, tmp_path_factory):
    import warnings

    from parkingtwin.params import Params
    from parkingtwin.tiles.build import build_geometry

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        store, _, _ = build_geometry(tiny_ds / "map.osm", tmp_path_factory.mktemp("svc_store") / "twin.zarr", Params())
    return Path(store.path)


@pytest.fixture
def tiny_store(_tiny_store, tmp_path):
    """A fresh copy of the tiny dataset's static store."""
    def make(name: str = "twin") -> Path:
        dst = tmp_path / f"{name}.zarr"
        shutil.copytree(_tiny_store, dst)
        return dst
    return make


@pytest.fixture(autouse=True)
def _no_leftover_processes():
    """A test that fails half way leaves no worker or robot running (one such worker once ran on for an hour);
    processes of module fixtures, started before, are theirs to stop."""
    from svc_helpers import STARTED, kill_started

    before = len(STARTED)
    yield
    kill_started(before)

"""Recording fixtures: a tiny sim sequence, its static store, and bags written from it with ``rosbags``."""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def seq(tmp_path_factory) -> Path:
    from parkingtwin.sim import generate

    out = tmp_path_factory.mktemp("bags") / "seq"
    generate("tiny", out, seed=5, frames=24)
    return out


@pytest.fixture(scope="session")
def _seq_store(seq, tmp_path_factory) -> Path:
    import dataclasses
    import json

    from parkingtwin.params import MapParams, Params
    from parkingtwin.tiles.build import build_geometry

    level = json.loads((seq / "map.json").read_text())["level"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        store, _, _ = build_geometry(seq / "map.osm", tmp_path_factory.mktemp("bag_store") / "twin.zarr",
                                     dataclasses.replace(Params(), map=MapParams(level=str(level))))
    return Path(store.path)


@pytest.fixture
def seq_store(_seq_store, tmp_path):
    """A fresh copy of the sequence's static store: ``seq_store("name")`` -> path."""
    def make(name: str = "twin") -> Path:
        dst = tmp_path / f"{name}.zarr"
        shutil.copytree(_seq_store, dst)
        return dst
    return make


@pytest.fixture(scope="session")
def zed_bag(seq, tmp_path_factory):
    """(bag path, world_from_odom file) of the sequence as a ZED robot records it: JPEG colour, 32FC1 depth, odometry
    and tf, in MCAP."""
    from parkingtwin.bags.write import BagEncoding, write_bag

    encoding = BagEncoding(camera="zed", storage="mcap", colour="jpeg", depth="32FC1", depth_skew_ms=4.0)
    got = write_bag(seq, tmp_path_factory.mktemp("zed") / "zed_bag", encoding)
    return Path(got["bag"]), Path(got["bag"] + ".world_from_odom.txt")

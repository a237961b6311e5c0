"""Shared fixtures: the real maps in the data folder (PARKINGTWIN_DATA, else ../shared/data) and the ICPARK static
twin, built once per session."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("PARKINGTWIN_DATA", ROOT.parent / "shared" / "data"))  # as parkingtwin.sim reads it
ICPARK = DATA / "ICPARK.osm"
LONDON = DATA / "london_multistorey_carpark.osm"
KINECT = DATA / "kinect_room_5frames"


# test files that must not run beside each other on the two xdist processes: the browser tests (each Chromium renders
# with SwiftShader on the CPU) and the object-storage tests (one S3 server per process, slow under load)
_GROUPS = {"test_dashboard.py": "chromium", "test_tileset_viewer.py": "chromium", "test_object_store.py": "s3",
           "test_shards.py": "s3", "test_fencing.py": "s3"}


def pytest_collection_modifyitems(config, items):
    """One xdist group per test file (its module fixtures built once), the files of ``_GROUPS`` sharing one."""
    for item in items:
        item.add_marker(pytest.mark.xdist_group(_GROUPS.get(item.path.name, str(item.path))))


@pytest.fixture(scope="session")
def icpark_plan():
    from parkingtwin.osm import read_floorplan

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return read_floorplan(ICPARK)


@pytest.fixture(scope="session")
def icpark_store(tmp_path_factory):
    """(store, summary, plan) of the whole ICPARK floor with default parameters."""
    from parkingtwin.params import Params
    from parkingtwin.tiles.build import build_geometry

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return build_geometry(ICPARK, tmp_path_factory.mktemp("icpark") / "twin.zarr", Params())


def write_osm(path: Path, nodes: dict[int, tuple[float, float]], ways: list[tuple[int, list[int], dict]]) -> Path:
    """A small OSM XML file: nodes {id: (lon, lat)}, ways [(id, [node ids], tags)]."""
    from parkingtwin.osm.write import write_osm_xml

    return write_osm_xml(path, nodes, ways, "test")


@pytest.fixture(scope="session")
def _london_template(tmp_path_factory):
    """A London level-1 store (34 spaces, a few tiles) built once; tests copy it."""
    import dataclasses

    from parkingtwin.params import MapParams, Params
    from parkingtwin.tiles.build import build_geometry

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        params = dataclasses.replace(Params(), map=MapParams(level="1"))
        store, _, _ = build_geometry(LONDON, tmp_path_factory.mktemp("template") / "twin.zarr", params)
    return Path(store.path)


@pytest.fixture
def fresh_store(_london_template, tmp_path):
    """A new writable copy of the London level-1 store for each call: ``fresh_store("name")``."""
    import shutil

    from parkingtwin.tiles.store import TileStore

    def make(name: str = "store"):
        shutil.copytree(_london_template, tmp_path / f"{name}.zarr")
        return TileStore.open(tmp_path / f"{name}.zarr", "r+")

    return make


@pytest.fixture(scope="session")
def s3_server():
    """A local S3-compatible server (moto's server mode, its own process on 127.0.0.1); the AWS_* variables point
    this process and its children at it. Yields the endpoint URL."""
    import os
    import socket
    import subprocess
    import sys
    import time
    import urllib.request

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    env = {"AWS_ENDPOINT_URL": url, "AWS_ACCESS_KEY_ID": "test", "AWS_SECRET_ACCESS_KEY": "test",
           "AWS_DEFAULT_REGION": "us-east-1"}
    before = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        for _ in range(200):
            try:
                urllib.request.urlopen(url, timeout=1).close()
                break
            except OSError:
                time.sleep(0.05)
        else:
            raise RuntimeError("moto server did not start")
        yield url
    finally:
        proc.terminate()
        proc.wait(10)
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture
def s3_bucket(s3_server, request):
    """A new, empty bucket on the local S3 server for one test: returns ``s3://<bucket>``."""
    import re

    import s3fs

    name = re.sub(r"[^a-z0-9-]", "-", request.node.name.lower())[:50].strip("-") + "-b"
    fs = s3fs.S3FileSystem(skip_instance_cache=True)
    fs.mkdir(name)
    return f"s3://{name}"

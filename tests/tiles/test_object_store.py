"""The store on object storage: every command on an ``s3://`` store served by a local S3 server (moto, its own
process), equal to the same run on a local directory; a commit is an exclusive claim, and a writer that loses it
says so and writes nothing."""

import json
import warnings

import numpy as np
import pytest
import torch

from parkingtwin.cli import main
from parkingtwin.params import Params
from parkingtwin.sim import generate
from parkingtwin.tiles.build import build_geometry
from parkingtwin.tiles.location import create_once
from parkingtwin.tiles.store import CommitLost, TileStore


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("obj") / "ds"
    generate("tiny", out, seed=5, frames=10)
    return out


def _json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def _states_equal(a: TileStore, b: TileStore) -> None:
    assert a.tiles == b.tiles
    for t in a.tiles:
        sa, sb = a.load_state(t), b.load_state(t)
        assert sa.version == sb.version and sa.log == sb.log
        for x, y in ((sa.floor, sb.floor), (sa.wall, sb.wall), (sa.ceiling, sb.ceiling)):
            assert torch.equal(x, y)


def test_every_command_on_object_storage(s3_bucket, tiny, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a store on object storage gets its preview picture in the current directory
    url = f"{s3_bucket}/lot/twin.zarr"
    assert main(["geometry", str(tiny / "map.osm"), "--out", url, "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["preview"] == "twin.preview.png"
    assert (tmp_path / "twin.preview.png").stat().st_size > 1000
    assert main(["reconstruct", str(tiny), "--store", url, "--json", "--out", str(tmp_path / "s3.glb")]) == 0
    assert _json(capsys)["frames"] == 10
    local = tmp_path / "local.zarr"
    assert main(["reconstruct", str(tiny), "--store", str(local), "--json"]) == 0
    capsys.readouterr()
    remote = TileStore.open(url)
    _states_equal(remote, TileStore.open(local))
    assert (tmp_path / "s3.glb").read_bytes() == (tmp_path / "local.glb").read_bytes()

    assert main(["store", "info", url, "--json"]) == 0
    info = _json(capsys)
    assert info["tiles_fused"] >= 1 and info["bytes_on_disk"] > 10_000
    assert main(["bake", url, "--json"]) == 0 and _json(capsys)["tiles_baked"] == 0  # reconstruct baked them all
    assert main(["assemble", url, "--out", str(tmp_path / "a.glb"), "--json"]) == 0
    assert _json(capsys)["mesh"]["bytes"] > 10_000

    other = tmp_path / "other.zarr"  # the same frames as another robot: a disjoint set to merge
    assert main(["geometry", str(tiny / "map.osm"), "--out", str(other), "--json"]) == 0
    assert main(["reconstruct", str(tiny), "--store", str(other), "--robot", "second", "--json"]) == 0
    capsys.readouterr()
    t = next(t for t in remote.tiles if remote.state_info(t))
    frames, floor = remote.state_info(t)["frames"], remote.load_state(t).floor
    assert main(["store", "merge", url, str(other), "--json"]) == 0
    assert _json(capsys)["tiles_merged"] == info["tiles_fused"]
    merged = TileStore.open(url)
    assert merged.state_info(t)["frames"] == 2 * frames
    assert torch.allclose(merged.load_state(t).floor, 2 * floor)


def test_a_second_writer_loses_the_commit_and_writes_nothing(s3_bucket, tiny):
    path = f"{s3_bucket}/twin.zarr"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        build_geometry(tiny / "map.osm", path, Params())
    a, b = TileStore.open(path, "r+"), TileStore.open(path, "r+")
    tile = a.tiles[0]
    sa, sb = a.load_state(tile), b.load_state(tile)
    sa.floor += 1.0
    sb.floor += 2.0
    assert a.commit_state(sa) == 1
    with pytest.raises(CommitLost, match="claimed version 1"):
        b.commit_state(sb)
    got = TileStore.open(path).load_state(tile)
    assert got.version == 1 and float(got.floor.max()) == 1.0  # the winner's arrays, untouched by the loser

    # a writer whose copy is behind the committed version loses too, even where the old claim was cleaned up
    for _ in range(2):
        a.commit_state(sa)
    assert int(TileStore.open(path).state_info(tile)["version"]) == 3
    sb.version = 0
    with pytest.raises(CommitLost, match="at version 3"):
        b.commit_state(sb)  # the claim of v1 was dropped with v1's arrays: the version check fences it

    # a writer that died after claiming v4 blocks the tile until its next owner drops the claim
    assert create_once(path, f".commits/{tile[0]}_{tile[1]}/v4", b'{"writer": "dead", "at": 1e12}')
    with pytest.raises(CommitLost, match="claimed version 4"):
        a.commit_state(sa)
    assert a.release_claims(tile) == 1
    assert a.commit_state(sa) == 4
    mine = json.dumps({"writer": a.writer, "at": 1e12}).encode()  # a write retried after a failure: its own claim
    assert create_once(path, f".commits/{tile[0]}_{tile[1]}/v5", mine) and a.commit_state(sa) == 5
    assert np.isclose(float(TileStore.open(path).load_state(tile).floor.max()), 1.0)


def test_bad_object_store_urls_say_what_to_check(s3_server, tiny, capsys):
    import os
    import subprocess
    import sys

    assert main(["store", "info", "s3://no-such-bucket/twin.zarr"]) == 2
    assert "no tile store there" in capsys.readouterr().err
    assert main(["geometry", str(tiny / "map.osm"), "--out", "s3://no-such-bucket/twin.zarr"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "bucket does not exist" in err[-1] and "check the bucket, AWS_ENDPOINT_URL" in err[-1]
    env = {**os.environ, "AWS_ENDPOINT_URL": "http://127.0.0.1:9", "AWS_MAX_ATTEMPTS": "1"}  # nothing listens there
    done = subprocess.run([sys.executable, "-m", "parkingtwin.cli", "store", "info", "s3://b/twin.zarr"],
                          capture_output=True, text=True, env=env)
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr[-2000:]
    assert "cannot open the object store" in done.stderr and "Traceback" not in done.stderr

"""Batch reconstruction on a local Dask cluster (real worker processes): the store equals the single-process run."""

import json

import pytest
import torch

from parkingtwin.cli import main
from parkingtwin.sim import generate
from parkingtwin.tiles.batch import partitions
from parkingtwin.tiles.store import TileStore


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("batch") / "ds"
    generate("tiny", out, seed=3, frames=16)
    return out


def test_partitions_cover_every_frame_once():
    parts = partitions([("a", "ra", 10), ("b", "rb", 7)], 4)
    frames = [(p.dataset, i) for p in parts for i in range(p.start, p.stop)]
    assert sorted(frames) == sorted([("a", i) for i in range(10)] + [("b", i) for i in range(7)])
    assert len(frames) == len(set(frames)) and max(p.stop - p.start for p in parts) == 5


def test_dask_run_equals_the_single_process_run(tiny, tmp_path, capsys):
    other = tmp_path / "other"  # a second sequence of the same lot (another seed: other cars, another route)
    generate("tiny", other, seed=8, frames=6)
    one, many = tmp_path / "one.zarr", tmp_path / "dask.zarr"
    # at the poses given: each partition's camera registers from a fresh track (its correction starts anew)
    exact = tmp_path / "exact.toml"
    exact.write_text("[registration]\nenabled = false\n")
    assert main(["reconstruct", str(tiny), str(other), "--store", str(one), "--params", str(exact), "--json"]) == 0
    capsys.readouterr()
    assert main(["reconstruct", str(tiny), str(other), "--store", str(many), "--workers", "2", "--partitions", "3",
                 "--params", str(exact), "--json"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert r["frames"] == 22 and r["partitions"] == 3 and r["dask_workers"] == 2 and len(r["robots"]) == 2
    a, b = TileStore.open(one), TileStore.open(many)
    fused = [t for t in a.tiles if a.state_info(t)]
    assert fused and fused == [t for t in b.tiles if b.state_info(t)]
    for t in fused:
        sa, sb = a.load_state(t), b.load_state(t)
        assert sa.log == sb.log
        for x, y in ((sa.floor, sb.floor), (sa.wall, sb.wall), (sa.ceiling, sb.ceiling)):
            scale = float(x.abs().max()) or 1.0
            assert float((x - y).abs().max()) <= 1e-5 * scale
    occ_a, occ_b = a.read_occupancy()[0], b.read_occupancy()[0]
    assert {k: v["state"] for k, v in occ_a.items()} == {k: v["state"] for k, v in occ_b.items()}
    # the same frames again are refused, not added twice
    assert main(["reconstruct", str(tiny), "--store", str(many), "--workers", "1", "--json"]) == 2
    assert "adding them would count them twice" in capsys.readouterr().err
    assert torch.equal(TileStore.open(many).load_state(fused[0]).floor, b.load_state(fused[0]).floor)


@pytest.mark.parametrize("flags, names", [
    (["--workers", "0"], "--workers"),
    (["--scheduler", "http://127.0.0.1:8786"], "--scheduler"),
    (["--workers", "2", "--scheduler", "tcp://127.0.0.1:8786"], "--workers"),
    (["--partitions", "0", "--workers", "1"], "--partitions"),
])
def test_bad_dask_flags_exit_2_before_any_work(tiny, tmp_path, capsys, flags, names):
    store = tmp_path / "s.zarr"
    assert main(["reconstruct", str(tiny), "--store", str(store), *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"parkingtwin: error: {names}:") and not store.exists()


def test_robot_names_one_sequence(tiny, tmp_path, capsys):
    assert main(["reconstruct", str(tiny), str(tiny), "--store", str(tmp_path / "s.zarr"), "--robot", "r1"]) == 2
    assert "names the frames of one sequence" in capsys.readouterr().err


def test_the_local_cluster_listens_on_loopback_and_serves_no_http():
    """`reconstruct --workers N`'s cluster: every socket on 127.0.0.1, and none answers HTTP (with its dashboard off
    alone, the scheduler still served /health, /metrics and its info pages on 127.0.0.1:8787)."""
    import http.client
    import urllib.error
    import urllib.request

    import psutil

    from parkingtwin.tiles.batch import dask_client

    with dask_client(1, None) as (client, _):
        assert client.submit(sum, [1, 2]).result() == 3
        procs = [psutil.Process(), *psutil.Process().children(recursive=True)]
        ports = {c.laddr for p in procs for c in p.net_connections("tcp") if c.status == "LISTEN"}
        assert ports and {a.ip for a in ports} == {"127.0.0.1"}
        for a in ports:
            for path in ("/health", "/metrics", "/info/main/workers.html", "/status"):
                try:
                    with urllib.request.urlopen(f"http://127.0.0.1:{a.port}{path}", timeout=2) as r:
                        assert r.status != 200, (a.port, path)
                except (http.client.HTTPException, OSError):  # (HTTP errors, refusals and dask's own protocol)
                    pass



def test_raw_partitions_are_brought_to_one_reference(tiny, tmp_path, capsys):
    """Frames without their exposure: each partition self-calibrates against its own first frame, and is brought to
    the twin's reference where it meets what was added before (tests/tiles/test_partition_gain.py), so the twin is
    one whole, as the single-process run's is."""
    import numpy as np

    from parkingtwin.fusion import CHANNELS

    ds = tiny
    raw = tmp_path / "raw.toml"
    raw.write_text("[dataset]\nphotometric = false\n[registration]\nenabled = false\n")
    one, many = tmp_path / "one.zarr", tmp_path / "dask.zarr"
    assert main(["reconstruct", str(ds), "--store", str(one), "--params", str(raw), "--json"]) == 0
    capsys.readouterr()
    assert main(["reconstruct", str(ds), "--store", str(many), "--workers", "2", "--partitions", "3",
                 "--params", str(raw), "--json"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert len(r["partition_gains"]) == 3 and sum(g["shared"] > 0 for g in r["partition_gains"]) >= 2
    a, b = TileStore.open(one), TileStore.open(many)
    w, y = CHANNELS.index("w"), CHANNELS.index("w_Y")
    stops = []
    for t in [t for t in a.tiles if a.state_info(t)]:
        sa, sb = a.load_state(t), b.load_state(t)
        for x, z in ((sa.floor, sb.floor), (sa.wall, sb.wall)):
            both = (x[w] > 0.3) & (z[w] > 0.3)
            ya, yb = x[y][both] / x[w][both], z[y][both] / z[w][both]
            ok = (ya > 0.03) & (yb > 0.03)
            stops.append(np.log2((ya[ok] / yb[ok]).numpy()))
    stops = np.concatenate(stops)  # the two twins, sample by sample: one gain apart (whichever reference each took)
    assert len(stops) > 500 and float(np.percentile(np.abs(stops - np.median(stops)), 90)) < 0.15

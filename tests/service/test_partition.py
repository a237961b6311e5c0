"""A partitioned network, in the manner of Jepsen: two router hosts meshed, a sharded worker behind each, the store on
an S3 server on a fifth host, four robots (two on each router host), all in network namespaces made by the test.
One worker's link to the store is cut and healed (it says so and waits, keeping its frames). The link between the
router hosts is cut (each side takes the other's range; the store's epochs fence the older owners off) and healed
(the frames each side kept are handed to the owner that lacks them); the link between one worker and its router is
cut and healed, and at the end a router is SIGKILLed while its robots still wait for their last frames to be held
(they dial the other router, and send again what no commit holds). Afterwards every robot knows each of its frames
held, and every frame the robots sent is in the store exactly once in every tile it touches: the twin equals the
offline run.

Needs root and iproute2 (``ip netns``); skipped elsewhere, saying why."""

from __future__ import annotations

import os
import signal
import sys
import time
import urllib.request

import msgpack
import pytest
import zenoh
from netns import Net, netns_available
from svc_helpers import EVERY_FRAME, EXACT_POSES, STARTED, assert_same_twin, finish, start, wait_ready
from test_worker import KEYS, offline

from parkingtwin.service.keys import EVERY_WORKER
from parkingtwin.service.messages import decode_tile
from parkingtwin.service.session import zenoh_config
from parkingtwin.tiles.store import TileStore

# it needs root and iproute2, and its nine processes take more than a core for a minute and a half: `.ci/run` runs it
# on its own after the suite (PARKINGTWIN_PARTITION=1), where it slows no other test
_WHY = ("set PARKINGTWIN_PARTITION=1 to run it (.ci/run does, after the suite)"
        if os.environ.get("PARKINGTWIN_PARTITION") != "1" else netns_available())
pytestmark = pytest.mark.skipif(_WHY is not None, reason=f"partition test: {_WHY}")

# a link's loss is seen in 1 s (zenoh's lease; its default is 10 s), and a lost link is dialled again every 0.2-1 s
_ZENOH = """{
  transport: { link: { tx: { lease: 1000, keep_alive: 4 } } },
  connect: { timeout_ms: -1, exit_on_failure: false,
             retry: { period_init_ms: 200, period_max_ms: 1000, period_increase_factor: 2 } },
}
"""
_PORT = 7447
_S3_PORT = 5000
_AWS = {"AWS_ACCESS_KEY_ID": "test", "AWS_SECRET_ACCESS_KEY": "test", "AWS_DEFAULT_REGION": "us-east-1"}


def _status(session, name: str) -> dict:
    try:
        replies = [r.ok for r in session.get(KEYS.status(name), timeout=1) if r.ok]
    except Exception:
        return {}
    return msgpack.unpackb(replies[0].payload.to_bytes()) if replies else {}


def _until(what: str, ok, timeout_s: float, detail=lambda: "") -> float:
    """Seconds until ``ok()`` holds; fails the test after ``timeout_s``, with ``detail()``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if ok():
            return time.monotonic() - t0
        time.sleep(0.1)
    pytest.fail(f"{what}: not within {timeout_s} s; {detail()}")


def _ranges(session, name: str) -> list[int]:
    return _status(session, name).get("shard", {}).get("ranges", [])


def _s3(net: Net, host: str, url: str) -> None:
    """moto's S3 server inside ``host``, up once ``url`` answers (from this process, over the test's link)."""
    start_in = net.run(host, [sys.executable, "-m", "moto.server", "-H", "0.0.0.0", "-p", str(_S3_PORT)])
    import subprocess

    STARTED.append(subprocess.Popen(start_in, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    for _ in range(300):
        try:
            urllib.request.urlopen(url, timeout=1).close()
            return
        except OSError:
            time.sleep(0.05)
    pytest.fail("moto server did not start in its namespace")


@pytest.fixture
def net():
    import s3fs

    n = Net(f"pt{os.getpid() % 100000}")
    try:
        yield n
    finally:
        for proc in STARTED:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
        n.close()
        s3fs.S3FileSystem.clear_instance_cache()  # no later test of this process may reach the test's S3 host


def test_cuts_heals_and_a_killed_router_lose_no_frame_and_fuse_none_twice(net, tiny_ds, tiny_store, tmp_path,
                                                                           monkeypatch):
    import s3fs

    ra, rb, wa, wb, s3 = (net.host(h) for h in ("ra", "rb", "wa", "wb", "s3"))
    mesh = net.link("mesh", ra, rb)
    a_up, b_up = net.link("wa-ra", wa, ra), net.link("wb-rb", wb, rb)
    a_s3, b_s3 = net.link("wa-s3", wa, s3), net.link("wb-s3", wb, s3)
    t_ra, t_rb, t_s3 = net.link("test-ra", None, ra), net.link("test-rb", None, rb), net.link("test-s3", None, s3)
    url = f"http://{t_s3[1]}:{_S3_PORT}"
    _s3(net, s3, url)
    monkeypatch.setenv("AWS_ENDPOINT_URL", url)
    for k, v in _AWS.items():
        monkeypatch.setenv(k, v)
    # an S3 filesystem another test of this process made (fsspec caches them, the endpoint not in the key) would
    # take the test's store for one on that test's server
    s3fs.S3FileSystem.clear_instance_cache()
    fs = s3fs.S3FileSystem(skip_instance_cache=True)
    fs.mkdir("twin")
    fs.put(str(tiny_store("live")), "twin/twin.zarr", recursive=True)
    live = "s3://twin/twin.zarr"

    cfg = tmp_path / "zenoh.json5"
    cfg.write_text(_ZENOH)
    (tmp_path / "p.toml").write_text("[service]\nbake_every_s = 0.3\ncommit_every_s = 0.5\nstatus_every_s = 0.3\n"
                                     + EVERY_FRAME + EXACT_POSES)
    ep = lambda addr: f"tcp/{addr}:{_PORT}"  # noqa: E731
    z = ["--config", str(cfg), "--json"]
    routers = {
        "ra": start("router", "--listen", ep(mesh[0]), "--listen", ep(a_up[1]), "--listen", ep(t_ra[1]), "--listen",
                    ep("127.0.0.1"), *z, prefix=tuple(net.run(ra, []))),
        "rb": start("router", "--listen", ep(b_up[1]), "--listen", ep(t_rb[1]), "--listen", ep("127.0.0.1"),
                    "--listen", ep(mesh[1]), "--connect", ep(mesh[0]), *z, prefix=tuple(net.run(rb, []))),
    }
    for r in routers.values():
        wait_ready(r)
    common = ["--store", live, "--mode", "client", "--params", str(tmp_path / "p.toml"), "--shard-peers", "wa,wb", *z]
    workers = {
        "wa": start("worker", *common, "--connect", ep(a_up[1]), "--name", "wa", "--shard", "0/2",
                    env={"AWS_ENDPOINT_URL": f"http://{a_s3[1]}:{_S3_PORT}", **_AWS}, prefix=tuple(net.run(wa, []))),
        "wb": start("worker", *common, "--connect", ep(b_up[1]), "--name", "wb", "--shard", "1/2",
                    env={"AWS_ENDPOINT_URL": f"http://{b_s3[1]}:{_S3_PORT}", **_AWS}, prefix=tuple(net.run(wb, []))),
    }
    assert wait_ready(workers["wa"])["shard"]["ranges"] == [0] and wait_ready(workers["wb"])["shard"]["ranges"] == [1]
    # this process's own sessions, one to each router (a client forwards nothing between them)
    with zenoh.open(zenoh_config("client", [ep(t_ra[1])])) as sa, \
            zenoh.open(zenoh_config("client", [ep(t_rb[1])])) as sb:
        _until("both workers see each other", lambda: set(_status(sa, "wa").get("shard", {}).get("workers", []))
               >= {"wa", "wb"} and set(_status(sb, "wb").get("shard", {}).get("workers", [])) >= {"wa", "wb"}, 30)
        # each robot dials its host's router, the other one when that is gone
        parts = {"r0": (ra, "0:8", mesh[1]), "r1": (ra, "8:15", mesh[1]), "r2": (rb, "15:23", mesh[0]),
                 "r3": (rb, "23:30", mesh[0])}
        robots = [start("robot", str(tiny_ds), "--robot", name, "--frames", frames, "--rate", "0.2", "--colour", "png",
                        "--resend-after", "3", "--ack-wait", "120", "--mode", "client", "--connect", ep("127.0.0.1"),
                        "--connect", ep(other), *z, prefix=tuple(net.run(host, [])))
                  for name, (host, frames, other) in parts.items()]
        _until("wa settled its first frames", lambda: _status(sa, "wa").get("shard", {}).get("settled"), 60)

        net.cut("wa-s3")  # the store out of one worker's reach: it says so, keeps its frames and goes on once back
        cut_at = time.monotonic()
        _until("wa said the store is unreachable", lambda: _status(sa, "wa").get("store_error"), 120)
        store_error_s = time.monotonic() - cut_at
        net.heal("wa-s3")
        _until("wa wrote to the store again", lambda: not _status(sa, "wa").get("store_error"), 120)
        print(f"store error reported {store_error_s:.1f} s after the cut, gone {time.monotonic() - cut_at:.1f} s")

        net.cut("mesh")  # the router hosts apart: each side fuses its own robots' frames and takes the other's range
        took_a = _until("wa took range 1 after the cut", lambda: 1 in _ranges(sa, "wa"), 15)
        took_b = _until("wb took range 0 after the cut", lambda: 0 in _ranges(sb, "wb"), 15)
        time.sleep(max(0.0, 6.0 - took_a - took_b))
        net.heal("mesh")
        _until("the workers meet again", lambda: "wb" in _status(sa, "wa").get("shard", {}).get("workers", []), 30)
        time.sleep(3.0)

        net.cut("wb-rb")  # one worker apart from its router: the other takes its ranges
        cut_at = time.monotonic()
        _until("wa took every range after wb's cut", lambda: _ranges(sa, "wa") == [0, 1], 15)
        took_c = time.monotonic() - cut_at
        time.sleep(2.0)
        net.heal("wb-rb")
        time.sleep(2.0)
        routers["ra"].send_signal(signal.SIGKILL)  # wa is cut off with it: wb takes the floor; ra's robots go to rb
        routers["ra"].wait(10)
        killed_at = time.monotonic()
        _until("wb took every range after router A died", lambda: _ranges(sb, "wb") == [0, 1], 30,
               lambda: _status(sb, "wb").get("shard"))
        took_d = time.monotonic() - killed_at
        ends = [finish(r, 240)[-1] for r in robots]
        assert sum(e["frames_sent"] for e in ends) == 30
        # every robot heard that a written commit holds each of its frames, in every range of the floor
        assert all(e["acks"]["unacked"] == 0 and e["acks"]["forgotten"] == 0 for e in ends), ends
        _until("wb's queue emptied", lambda: _status(sb, "wb").get("queue", 1) == 0, 60)
        got = [decode_tile(r.ok.payload.to_bytes()) for r in sb.get(KEYS.tile("*"), timeout=20, **EVERY_WORKER)
               if r.ok is not None]
    floor = sorted(f"{i}_{j}" for i, j in TileStore.open(live).tiles)
    assert sorted(u["tile"] for u in got) == floor  # a dashboard asking now sees the whole floor, from wb
    workers["wb"].send_signal(signal.SIGTERM)
    b = finish(workers["wb"])[-1]
    workers["wa"].send_signal(signal.SIGTERM)  # cut off: what it still holds must not land
    a = finish(workers["wa"])[-1]
    print(f"takeovers after the cut {took_a:.2f} / {took_b:.2f} s, after wb's cut {took_c:.2f} s, after the router's "
          f"kill {took_d:.2f} s; wa {a['shard']['fenced']} {a['shard']['handoffs']}; wb {b['shard']['fenced']} "
          f"{b['shard']['handoffs']}; resends wa {a['resends']} wb {b['resends']}; robots {[e['acks'] for e in ends]}")
    assert max(took_a, took_b, took_c, took_d) < 5.0
    assert a["shard"]["fenced"] and b["shard"]["fenced"]  # each side's late commits of the range it lost: refused
    assert a["shard"]["handoffs"].get("received", 0) + b["shard"]["handoffs"].get("received", 0) > 0
    assert b["rejects"] == {} and b["drops"] == {}, b
    reopened, ref = TileStore.open(live), offline(tiny_ds, tiny_store("ref"))
    def frames(store, t):  # the frame indices a tile holds (each robot sent its own indices, seq = index)
        return set().union(*store.load_state(t).log.frames.values())

    lost = {t: sorted(frames(ref, t) - frames(reopened, t)) for t in reopened.tiles}
    assert not any(lost.values()), (lost, a["shard"], b["shard"])
    assert reopened.dirty_tiles() == []
    assert_same_twin(reopened, ref, rtol=1e-5)

"""Hostile senders and broken storage: memory bounded by configuration, one robot's flood never costs another robot
a frame, and the worker stays alive."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import threading
import time

import msgpack
import psutil
import pytest
import zenoh
from svc_helpers import finish, frame_message, start, wait_ready, worker_in_process

from parkingtwin.datasets import IcparkDataset
from parkingtwin.service.keys import Keys
from parkingtwin.service.session import free_port, zenoh_config

KEYS = Keys("demo", "B1")


def test_a_flooding_robot_never_costs_another_robot_a_frame(tiny_ds, tiny_store):
    ds = IcparkDataset(tiny_ds)
    heavy = [frame_message(ds, i % len(ds), "noisy", i) for i in range(120)]
    calm = [frame_message(ds, i, "robot-2", i) for i in range(20)]
    with worker_in_process(tiny_store(), status_every_s=0.5, queue=8) as (worker, cs, _):
        time.sleep(0.5)

        def flood() -> None:
            for data in heavy:  # as fast as the link takes them: far faster than the worker fuses
                cs.put(KEYS.frames("noisy"), data, congestion_control=zenoh.CongestionControl.BLOCK)

        t = threading.Thread(target=flood)
        t.start()
        for data in calm:  # 5 frames/s: well within what the worker fuses, even on a loaded machine
            cs.put(KEYS.frames("robot-2"), data, congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(0.2)
        t.join()
        end = time.monotonic() + 120
        while time.monotonic() < end and (worker.stats.received < 140 or not worker.inbox.empty()):
            time.sleep(0.1)
        time.sleep(0.5)
        st = worker.stats
        assert st.drops.get("queue_full", 0) > 0, st  # the flood lost frames: its own
        assert all(("robot-2", i) in worker.session_log for i in range(20)), worker.robots
        assert worker.robots["robot-2"]["frames"] == 20
        assert st.fused + sum(st.drops.values()) + sum(st.rejects.values()) == st.received == 140


def test_huge_messages_do_not_grow_the_worker(tiny_ds, tiny_store):
    ds = IcparkDataset(tiny_ds)
    ep = f"tcp/127.0.0.1:{free_port()}"
    worker = start("worker", "--store", str(tiny_store()), "--listen", ep, "--json")
    wait_ready(worker)
    proc = psutil.Process(worker.pid)
    with zenoh.open(zenoh_config("peer", [ep])) as cs:
        time.sleep(1.0)
        before = proc.memory_info().rss
        blob = b"\x00" * (400 * 2**20)
        for _ in range(4):  # 1.6 GB offered; [service] max_message_bytes is 16 MB
            cs.put(KEYS.frames("r1"), blob, congestion_control=zenoh.CongestionControl.BLOCK)
        del blob
        over = b"\x00" * (20 * 2**20)  # over the limit but under zenoh's own: counted as oversize
        cs.put(KEYS.frames("r1"), over, congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(2.0)
        peak = proc.memory_info().rss
        cs.put(KEYS.frames("r1"), frame_message(ds, 0, "r1", 0), congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(1.5)
    worker.terminate()  # SIGTERM: the worker fuses what it holds, checkpoints and says so
    s = finish(worker)[-1]
    assert (peak - before) / 2**20 < 200, (before, peak)
    assert s["rejects"].get("oversize") == 1 and s["frames_fused"] == 1, s


@pytest.fixture
def small_disk(tmp_path):
    """A 64 MB tmpfs of its own, so that the test can make it read-only or fill it (needs root, as in CI)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64m", "tmpfs", str(disk)], capture_output=True, text=True,
                       check=False)
    if r.returncode:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip()}): the storage-fault tests need root")
    yield disk
    subprocess.run(["umount", "-l", str(disk)], check=False)


def _send(cs, ds, seqs, robot="r1"):
    for i in seqs:
        cs.put(KEYS.frames(robot), frame_message(ds, i % len(ds), robot, i),
               congestion_control=zenoh.CongestionControl.BLOCK)


def _wait(cond, timeout_s=60.0, what=""):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def _stored_frames(path, robot="r1") -> set[int]:
    from parkingtwin.tiles.store import TileStore

    store = TileStore.open(path)
    return {seq for t in store.tiles for seq in store.load_state(t).log.frames.get(robot, ())}


def _survive(worker, cs, ds, path, break_disk, mend_disk, errno: int):
    _send(cs, ds, range(0, 10))
    _wait(lambda: worker.stats.fused == 10 and worker.inbox.empty(), what="10 frames fused")
    assert worker.wait_baked(60)
    break_disk()
    _send(cs, ds, range(10, 20))
    _wait(lambda: (worker.store_error() or {}).get("errno") == errno, what=f"store_error errno {errno}")
    status = msgpack.unpackb(next(iter(cs.get(KEYS.status("worker"), timeout=10))).ok.payload.to_bytes())
    assert status["store_error"]["errno"] == errno and status["store_error"]["path"]  # alive, and says why
    mend_disk()
    _wait(lambda: worker.store_error() is None and worker.inbox.empty() and worker.stats.fused == 20, 90,
          "the store writable again and every frame fused")
    assert worker.wait_baked(60)
    assert worker.stats.drops == {} and worker.stats.rejects == {}
    assert _stored_frames(path) == set(range(20))  # nothing lost, each frame once


def test_a_read_only_store_pauses_the_worker_until_it_is_writable(tiny_ds, tiny_store, small_disk):
    path = small_disk / "twin.zarr"
    shutil.copytree(tiny_store(), path)
    ds = IcparkDataset(tiny_ds)
    state = str(path / "state")

    def read_only() -> None:  # a read-only bind mount over the tiles' states (the lock files stay open elsewhere)
        subprocess.run(["mount", "--bind", state, state], check=True)
        subprocess.run(["mount", "-o", "remount,bind,ro", state], check=True)

    with worker_in_process(path, status_every_s=0.2) as (worker, cs, _):
        time.sleep(0.5)
        _survive(worker, cs, ds, path, read_only, lambda: subprocess.run(["umount", state], check=True), errno=30)


def test_a_full_disk_pauses_the_worker_until_there_is_room(tiny_ds, tiny_store, small_disk):
    path = small_disk / "twin.zarr"
    shutil.copytree(tiny_store(), path)
    ds = IcparkDataset(tiny_ds)
    filler = small_disk / "filler"

    def fill() -> None:
        with open(filler, "wb") as f:
            try:
                while True:
                    f.write(b"\x00" * 2**20)
                    f.flush()
            except OSError:
                pass

    with worker_in_process(path, status_every_s=0.2) as (worker, cs, _):
        time.sleep(0.5)
        _survive(worker, cs, ds, path, fill, filler.unlink, errno=28)


def test_a_robot_counts_the_frames_over_the_message_limit_instead_of_sending_them(tiny_ds, tiny_store):
    """Frame messages over the worker's link limit once vanished (zenoh drops them before the worker sees them):
    the robot refuses each before sending and says how many; the worker counts no frame it never got."""
    from parkingtwin.service.robot import ReplayOptions, replay

    with worker_in_process(tiny_store(), status_every_s=0.2) as (worker, session, _):
        sizes = replay(session, tiny_ds, KEYS, "r7", ReplayOptions(None, range(0, 3), "png"))
        small = int(sizes["kb_per_frame"] * 1024 * 0.5)  # a limit half of what a frame takes
        r = replay(session, tiny_ds, KEYS, "r8", ReplayOptions(None, range(3, 7), "png", max_bytes=small))
        assert r["frames_sent"] == 0 and r["oversize"] == 4
        end = time.monotonic() + 20
        while worker.stats.fused < 3 and time.monotonic() < end:
            time.sleep(0.1)
        assert worker.stats.fused == 3 and sizes["oversize"] == 0


def test_a_store_deleted_under_the_worker_is_one_line_and_exit_2_and_never_rebuilt(tiny_ds, tiny_store, tmp_path):
    """The worker's store disappears mid-run (deleted, a bucket emptied): the worker keeps taking frames (no
    internal_error for a valid one), writes nothing into what is left (before, zarr made a broken store of its
    pieces, or the worker died with a KeyError traceback on S3), and at close says so in one line, exit 2."""
    store = tiny_store("live")
    params = tmp_path / "p.toml"
    params.write_text("[service]\nstore_retry_s = 2.0\ncommit_every_s = 0.3\n")
    ep = f"tcp/127.0.0.1:{free_port()}"
    worker = start("worker", "--store", str(store), "--listen", ep, "--params", str(params), "--json")
    wait_ready(worker)
    assert finish(start("robot", str(tiny_ds), "--robot", "r1", "--frames", "0:10", "--rate", "40", "--connect", ep,
                        "--json"))[-1]["frames_sent"] == 10
    _quiet(store)  # every commit and bake of those frames written
    shutil.rmtree(store)
    sent = finish(start("robot", str(tiny_ds), "--robot", "r1", "--frames", "10:20", "--rate", "40", "--connect",
                        ep, "--json", "--ack-wait", "3"))[-1]
    assert sent["frames_sent"] == 10 and sent["acks"]["unacked"] == 10  # none held: the robot knows it
    time.sleep(1.5)
    worker.send_signal(signal.SIGINT)
    out, err = worker.communicate(timeout=60)
    assert worker.returncode == 2, err[-2000:]
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "is gone" in lines[0] and str(store) in lines[0] and "Traceback" not in err, err
    assert not store.exists()  # nothing written into what was left
    statuses = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    assert all("internal_error" not in s.get("rejects", {}) for s in statuses)


def _quiet(folder, still_s: float = 1.0, timeout_s: float = 60.0) -> None:
    """Wait until no file under ``folder`` has changed for ``still_s`` (a worker's commits and bakes written)."""
    def snapshot():
        return sorted((str(p), p.stat().st_mtime_ns, p.stat().st_size) for p in folder.rglob("*") if p.is_file())

    end, last, since = time.monotonic() + timeout_s, None, time.monotonic()
    while time.monotonic() < end:
        now = snapshot()
        if now != last:
            last, since = now, time.monotonic()
        elif time.monotonic() - since >= still_s:
            return
        time.sleep(0.2)
    raise AssertionError(f"{folder} kept changing for {timeout_s} s")


def _moto(port: int) -> subprocess.Popen:
    """An S3-compatible server (moto) of its own on 127.0.0.1:``port``, empty, up."""
    import sys
    import urllib.request

    proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    for _ in range(200):
        try:
            urllib.request.urlopen(f"http://127.0.0.1:{port}", timeout=1).close()
            return proc
        except OSError:
            time.sleep(0.05)
    raise RuntimeError("moto server did not start")


def test_an_s3_server_that_restarts_empty_is_one_line_and_exit_2(tiny_ds, tiny_store, tmp_path, monkeypatch):
    """The object store's server dies mid-run and comes back empty: before, the worker died at close with a
    KeyError traceback (close -> checkpoint -> wall reach -> samples) and once counted a valid frame as
    internal_error; now it keeps serving, counts nothing as internal_error, and exits 2 with one line."""
    import s3fs

    port = free_port()
    env = {"AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}", "AWS_ACCESS_KEY_ID": "test",
           "AWS_SECRET_ACCESS_KEY": "test", "AWS_DEFAULT_REGION": "us-east-1"}
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    server = _moto(port)
    try:
        fs = s3fs.S3FileSystem(skip_instance_cache=True)
        fs.mkdir("gone")
        fs.put(str(tiny_store("live")), "gone/twin.zarr", recursive=True)
        params = tmp_path / "p.toml"
        params.write_text("[service]\nstore_retry_s = 2.0\ncommit_every_s = 0.3\n")
        ep = f"tcp/127.0.0.1:{free_port()}"
        worker = start("worker", "--store", "s3://gone/twin.zarr", "--listen", ep, "--params", str(params), "--json",
                       env=env)
        wait_ready(worker)
        assert finish(start("robot", str(tiny_ds), "--robot", "r1", "--frames", "0:10", "--rate", "40",
                            "--connect", ep, "--json"))[-1]["frames_sent"] == 10
        time.sleep(1.5)
        server.terminate()
        server.wait(10)
        server = _moto(port)  # back, empty
        second = start("robot", str(tiny_ds), "--robot", "r1", "--frames", "10:20", "--rate", "40", "--connect", ep,
                       "--json", "--ack-wait", "3")
        second.wait(60)
        assert worker.poll() is None, worker.communicate()[1][-3000:]
        sent = finish(second)[-1]
        assert sent["frames_sent"] == 10 and sent["acks"]["unacked"] == 10  # the robot knows none is held
        time.sleep(1.5)
        worker.send_signal(signal.SIGINT)
        out, err = worker.communicate(timeout=90)
    finally:
        server.terminate()
        server.wait(10)
    assert worker.returncode == 2, err[-2000:]
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "is gone" in lines[0] and "Traceback" not in err, err[-2000:]
    statuses = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    assert all("internal_error" not in s.get("rejects", {}) for s in statuses)

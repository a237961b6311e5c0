"""Two workers share one floor (tile ranges, zenoh liveliness leases); one is SIGKILLed mid-run and the other takes
its tiles from their last checkpoint: every frame sent is fused exactly once into every tile it touches (the store
equals the offline run), on a local store and on a local S3 server."""

from __future__ import annotations

import signal
import time

import msgpack
import pytest
import s3fs
import zenoh
from svc_helpers import EVERY_FRAME, EXACT_POSES, assert_same_twin, finish, frame_message, start, wait_ready
from test_worker import KEYS, offline

from parkingtwin.errors import InputError
from parkingtwin.service.keys import EVERY_WORKER
from parkingtwin.service.messages import decode_tile
from parkingtwin.service.session import free_port, zenoh_config
from parkingtwin.service.settled import Settled
from parkingtwin.service.shards import ReplayBuffer, parse_shard, shard_ranges
from parkingtwin.tiles.store import TileStore


def test_shard_flags_and_ranges():
    assert parse_shard("1/3") == (1, 3) and parse_shard("auto") == "auto"
    for bad in ("3/3", "-1/2", "a/b", "1", "0/0", "1/2/3"):
        with pytest.raises(InputError, match="--shard"):
            parse_shard(bad)
    tiles = [(i, j) for i in range(3) for j in range(3)]
    ranges = shard_ranges(tiles, 4)
    assert sorted(t for r in ranges for t in r) == sorted(tiles) and [len(r) for r in ranges] == [2, 2, 2, 3]
    buf = ReplayBuffer(max_bytes=25)
    for seq in range(4):
        buf.add(0.0, "k", "r", seq, b"0123456789")
    assert [it[3] for it in buf.items] == [2, 3] and buf.overflow == 2  # the oldest go past the bound
    held = Settled()
    held.add("r", 2)
    buf.prune([held])
    assert [it[3] for it in buf.items] == [3] and buf.bytes == 10


def _status(session, name: str) -> dict:
    replies = [r.ok for r in session.get(KEYS.status(name), timeout=2) if r.ok]
    return msgpack.unpackb(replies[0].payload.to_bytes()) if replies else {}


def _wait_for(session, name: str, ok, timeout_s: float, what: str) -> dict:
    """Worker ``name``'s status once ``ok(status, committed_through, robots_fused_past_it)`` holds."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        s = _status(session, name)
        done = s.get("shard", {}).get("committed_through") or {}
        behind = [k for k, r in s.get("robots", {}).items() if r.get("seq", -1) > done.get(k, -1)]
        if s and ok(s, done, behind):
            return s
        time.sleep(0.1)
    pytest.fail(f"{name} never {what}: {s}")


@pytest.mark.parametrize("where", ["local", "s3"])
def test_a_killed_workers_tiles_are_taken_over_and_every_frame_fused_once(where, tiny_ds, tiny_store, tmp_path,
                                                                         request):
    local, ref = tiny_store("live"), tiny_store("ref")
    if where == "s3":
        bucket = request.getfixturevalue("s3_bucket")
        s3fs.S3FileSystem(skip_instance_cache=True).put(str(local), f"{bucket[5:]}/twin.zarr", recursive=True)
        live = f"{bucket}/twin.zarr"
    else:
        live = str(local)
    (tmp_path / "p.toml").write_text("[service]\nbake_every_s = 0.3\ncommit_every_s = 0.3\nstatus_every_s = 0.3\n"
                                     + EVERY_FRAME + EXACT_POSES)
    # wa commits seldom: when it is killed it holds fused frames it has not committed, which wb must fuse again
    (tmp_path / "a.toml").write_text("[service]\nbake_every_s = 0.3\ncommit_every_s = 2.0\nstatus_every_s = 0.3\n"
                                     + EVERY_FRAME + EXACT_POSES)
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = start("router", "--listen", ep, "--json")
    wait_ready(router)
    common = ["--store", live, "--connect", ep, "--mode", "peer", "--params", str(tmp_path / "p.toml"), "--json"]
    wa = start("worker", *common[:-2], str(tmp_path / "a.toml"), "--json", "--name", "wa", "--shard", "0/2")
    # no --idle-exit: on a loaded machine the robots may start later than that (wb left, wa took its range)
    wb = start("worker", *common, "--name", "wb", "--shard", "1/2")
    assert wait_ready(wa)["shard"]["ranges"] == [0] and wait_ready(wb)["shard"]["ranges"] == [1]

    def send(parts):
        return [start("robot", str(tiny_ds), "--robot", f"r{k}", "--frames", f"{a}:{b}", "--rate", "1.5", "--colour",
                      "png", "--connect", ep, "--json") for k, (a, b) in enumerate(parts)]

    # two halves, so that wa has committed before it is killed, whatever the machine's load: the first half is
    # fused and committed whole; wa is killed while it holds frames of the second half it has not committed yet
    robots = send([(0, 4), (8, 11), (15, 19), (23, 26)])
    with zenoh.open(zenoh_config("client", [ep])) as session:
        sent = sum(finish(r)[-1]["frames_sent"] for r in robots)
        _wait_for(session, "wa", lambda s, done, behind: done and not behind, 60, "committed the first half")
        # a late joiner's query of the whole floor: every tile once, each from its own worker (a prior or a bake)
        got = [decode_tile(r.ok.payload.to_bytes()) for r in session.get(KEYS.tile("*"), timeout=20, **EVERY_WORKER)
               if r.ok is not None]
        assert sorted(u["tile"] for u in got) == sorted(f"{i}_{j}" for i, j in TileStore.open(live).tiles)
        if {u["worker"] for u in got} != {"wa", "wb"}:
            wb.poll()
            pytest.fail(f"{[(u['tile'], u['worker'], u['version']) for u in got]}; wb exit {wb.returncode}; wa "
                        f"{_status(session, 'wa').get('shard')}; wb {_status(session, 'wb').get('shard')}; "
                        f"{wb.stderr.read()[-3000:] if wb.returncode is not None else ''}")
        robots = send([(4, 8), (11, 15), (19, 23), (26, 30)])
        _wait_for(session, "wa", lambda s, done, behind: bool(behind), 60, "fused a frame it had not committed")
        wa.send_signal(signal.SIGKILL)
        wa.wait(10)
        killed_at = time.monotonic()
        while time.monotonic() - killed_at < 20 and 0 not in _status(session, "wb").get("shard", {}).get("ranges", []):
            time.sleep(0.1)
        takeover_s = time.monotonic() - killed_at
        sent += sum(finish(r)[-1]["frames_sent"] for r in robots)
        end = time.monotonic() + 60  # every frame sent reached wb and its queue is empty: stop it as systemd would
        while time.monotonic() < end and not (_status(session, "wb").get("frames_received", 0) >= sent
                                              and _status(session, "wb").get("queue", 1) == 0):
            time.sleep(0.2)
    wb.send_signal(signal.SIGTERM)
    status = finish(wb)[-1]
    router.terminate()
    router.wait(10)
    assert sent == 30
    sh = status["shard"]
    assert sh["ranges"] == [0, 1] and [t["range"] for t in sh["takeovers"]] == [0], (sh, status.get("last_reject"))
    assert sh["takeovers"][0]["from"] == "wa" and sh["takeovers"][0]["frames_fused_again"] >= 1, sh
    assert takeover_s < 10, takeover_s
    print(f"takeover seen {takeover_s:.2f} s after the SIGKILL; {sh['takeovers'][0]}")
    assert status["drops"] == {} and status["rejects"] == {}, status
    # nothing lost on the way (a frame a robot sent again, having heard of no commit, is counted apart); the store
    # check below: fused once
    assert status["frames_received"] - status["resends"].get("received", 0) == sent, status
    reopened = TileStore.open(live)
    assert reopened.dirty_tiles() == []
    assert_same_twin(reopened, offline(tiny_ds, ref))


def test_auto_learns_the_ranges_stands_by_and_takes_an_orphan():
    from parkingtwin.service.shards import ShardPolicy, Shards

    ep = f"tcp/127.0.0.1:{free_port()}"
    tiles = [(i, 0) for i in range(6)]
    with zenoh.open(zenoh_config("peer", listen=[ep])) as s1, zenoh.open(zenoh_config("peer", [ep])) as s2:
        tokens = [s.liveliness().declare_token(KEYS.status(n)) for s, n in ((s1, "a"), (s2, "b"))]
        a = Shards(s1, KEYS, "a", tiles, (0, 3), ShardPolicy(0.2)).start(wait_s=0.3)
        time.sleep(0.3)  # a's token reaches the other session
        b = Shards(s2, KEYS, "b", tiles, "auto", ShardPolicy(0.2)).start(wait_s=0.3)
        assert a.owned == {0} and b.n == 3 and b.owned == {1, 2} and b.tiles == frozenset(tiles[2:])
        with pytest.raises(InputError, match="cut it into 3 ranges"):
            Shards(s2, KEYS, "c", tiles, (0, 2)).start(wait_s=0.3)
        late = Shards(s2, KEYS, "d", tiles, (1, 3)).start(wait_s=0.3)
        assert late.owned == set()  # its range is held: it stands by
        late.close()
        a.close()
        tokens[0].undeclare()
        end = time.monotonic() + 5
        while not (got := b.poll()) and time.monotonic() < end:
            time.sleep(0.05)
        assert [(r, last) for r, last, _ in got] == [(0, "a")]
        b.close()


def _put_frames(session: zenoh.Session, ds, frames: range, robot: str = "r1") -> None:
    for i in frames:
        session.put(KEYS.frames(robot), frame_message(ds, i, robot), congestion_control=zenoh.CongestionControl.BLOCK)


def _until(check, timeout_s: float, what: str) -> None:
    end = time.monotonic() + timeout_s
    while not check():
        if time.monotonic() > end:
            pytest.fail(f"not {what} within {timeout_s} s")
        time.sleep(0.1)


def test_a_worker_fenced_off_its_range_stops_writing(tiny_ds, tiny_store):
    """Another worker takes the range (a new epoch in the store) while this one still runs, cut off from the
    others: its next checkpoint is refused, nothing it writes lands, and it gives the range up, saying so."""
    import threading

    from parkingtwin.datasets import IcparkDataset
    from parkingtwin.params import Params, ServiceParams
    from parkingtwin.service.worker import Worker, WorkerOptions

    live = tiny_store("fenced")
    ds = IcparkDataset(tiny_ds)
    params = Params(service=ServiceParams(bake_every_s=0.3, commit_every_s=0.3, status_every_s=0.3, queue_s=0.0))
    ep, stop = f"tcp/127.0.0.1:{free_port()}", threading.Event()
    with zenoh.open(zenoh_config("peer", listen=[ep])) as ws, zenoh.open(zenoh_config("peer", [ep])) as cs:
        options = WorkerOptions(params=params, shard=(0, 1))
        worker = Worker(ws, TileStore.open(live, "r+"), "demo", "B1", options).start()
        thread = threading.Thread(target=worker.run, args=(stop,), daemon=True)
        thread.start()
        try:
            assert worker.shards.epochs == {0: 1}
            def versions() -> dict:
                store = TileStore.open(live)
                return {t: store.state_info(t).get("version", 0) for t in store.tiles}

            _put_frames(cs, ds, range(0, 6))
            _until(lambda: worker.stats.fused == 6 and any(versions().values()), 60, "committed")
            assert TileStore.open(live, "r+").new_epoch("0of1") == 2  # the range taken over
            _until(worker.committer.idle, 30, "idle")  # (a commit that passed its last check before the takeover)
            before = versions()
            _put_frames(cs, ds, range(6, 12))
            _until(lambda: worker.shards.fenced, 60, "fenced off")
            status = worker.status_message()["shard"]
            assert status["ranges"] == [] and status["fenced"][0]["range"] == 0
            assert "taken over" in status["fenced"][0]["why"]
            time.sleep(1.0)  # more checkpoints would have come by now
            assert versions() == before
        finally:
            stop.set()
            thread.join(30)
            worker.close()


@pytest.mark.parametrize("peers", [None, frozenset({"a", "b"})])
def test_a_forged_owner_token_holds_a_range_only_without_named_peers(peers):
    """A peer declares an owner token (and a status token) for range 1 under a name no worker has. Without named
    peers it holds the range after its owner goes (the forgery works); with ``--shard-peers a,b`` it is ignored,
    counted, and the range is taken over."""
    from parkingtwin.service.shards import ShardPolicy, Shards

    ep = f"tcp/127.0.0.1:{free_port()}"
    tiles = [(i, 0) for i in range(4)]
    with zenoh.open(zenoh_config("peer", listen=[ep])) as s1, zenoh.open(zenoh_config("peer", [ep])) as s2:
        tokens = [s1.liveliness().declare_token(KEYS.status("a")), s2.liveliness().declare_token(KEYS.status("b"))]
        a = Shards(s1, KEYS, "a", tiles, (0, 2), ShardPolicy(0.2, peers=peers)).start(wait_s=0.3)
        b = Shards(s2, KEYS, "b", tiles, (1, 2), ShardPolicy(0.2, peers=peers)).start(wait_s=0.3)
        forged = [s2.liveliness().declare_token(KEYS.owner("1of2", "0forger")),
                  s2.liveliness().declare_token(KEYS.status("0forger"))]
        time.sleep(0.5)
        b.close()
        tokens[1].undeclare()
        end = time.monotonic() + 3
        while not (got := a.poll()) and time.monotonic() < end:
            time.sleep(0.05)
        if peers is None:
            assert got == [] and "0forger" in a.owners[1]  # the forgery holds range 1
        else:
            assert [r for r, _, _ in got] == [1] and "0forger" not in a.owners[1]
            assert a.status()["ignored_owners"].get("0forger", 0) >= 1
        for t in forged + tokens[:1]:
            t.undeclare()
        a.close()


def test_shard_peers_flag_is_checked(tmp_path, capsys):
    from parkingtwin.cli import main

    assert main(["worker", "--store", str(tmp_path / "x.zarr"), "--shard-peers", "a,b"]) == 2
    assert "--shard is not given" in capsys.readouterr().err
    assert main(["worker", "--store", str(tmp_path / "x.zarr"), "--shard", "0/2", "--name", "c",
                 "--shard-peers", "a,b"]) == 2
    assert "does not name this worker" in capsys.readouterr().err

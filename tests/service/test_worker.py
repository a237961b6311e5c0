"""The live service on loopback with real zenoh sessions: robots in their own processes, the worker in its own
(or in this process for the hostile-input tests), the twin compared with offline ``reconstruct``."""

from __future__ import annotations

import json
import signal
import threading
import time
import warnings

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from svc_helpers import EVERY_FRAME, EXACT_POSES, assert_same_twin, finish, start, wait_ready, worker_in_process

from parkingtwin.datasets import IcparkDataset
from parkingtwin.params import DatasetParams, ExposureParams, Params, RegistrationParams
from parkingtwin.service.checkpoints import LIVE_STEP_EV
from parkingtwin.service.keys import Keys
from parkingtwin.service.messages import FrameHeader, decode_tile, encode_frame, pack
from parkingtwin.service.session import free_port, zenoh_config
from parkingtwin.service.watch import Watcher
from parkingtwin.service.worker import Worker, WorkerOptions
from parkingtwin.tiles.reconstruct import FuseRun, reconstruct
from parkingtwin.tiles.store import TileStore
from parkingtwin.tiles.tileset import root_transform
from tests.tiles.validators import gltf_findings, validate_3dtiles

KEYS = Keys("demo", "B1")


def offline(tiny_ds, store_path) -> TileStore:
    """The offline twin at the poses given (see ``svc_helpers.EXACT_POSES``)."""
    store = TileStore.open(store_path, "r+")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reconstruct(tiny_ds, store, params=Params(registration=RegistrationParams(enabled=False)))
    return TileStore.open(store_path)


def test_three_robots_give_the_offline_twin(tiny_ds, tiny_store, tmp_path):
    live, ref = tiny_store("live"), tiny_store("ref")
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    (tmp_path / "p.toml").write_text("[service]\n" + EVERY_FRAME + EXACT_POSES)
    worker = start("worker", "--store", str(live), "--listen", ep, "--idle-exit", "4", "--params",
                   str(tmp_path / "p.toml"), "--json")
    wait_ready(worker)
    with zenoh.open(zenoh_config("peer", [ep])) as session:
        watcher = Watcher(session, KEYS, tmp_path / "watch", tileset=True).start()
        stop = threading.Event()
        # polled while the robots drive, as `parkingtwin watch` does: a texture-only update patches the version
        # before it, and a watcher that only looked after the worker had gone could not ask for a whole tile
        follow = threading.Thread(target=lambda: [watcher.poll(0.2) for _ in iter(stop.is_set, True)])
        follow.start()
        robots = [start("robot", str(tiny_ds), "--robot", f"r{k}", "--frames", f"{10 * k}:{10 * k + 10}", "--rate", "8",
                        "--colour", "png", "--connect", ep, "--json") for k in range(3)]
        sent = sum(finish(r)[-1]["frames_sent"] for r in robots)
        status = finish(worker)[-1]
        stop.set()
        follow.join()
        for _ in range(5):
            watcher.poll(0.2)
        tileset = watcher.write_tileset()
        watcher.close()
    assert sent == 30
    # (a robot that heard of no commit in time sends a frame again: known, never fused twice)
    assert status["frames_received"] - status["resends"].get("received", 0) == 30, status
    assert status["frames_fused"] == 30 and status["resends"].get("known", 0) == status["resends"].get("received", 0)
    assert status["drops"] == {} and status["rejects"] == {}, status
    assert status["state"] == "normal", status  # every frame fused, the queues empty
    assert status["tiles_published"] >= 1 and status["latency_ms"]["p50"] is not None
    assert set(status["robots"]) == {"r0", "r1", "r2"}
    memory = status["memory_mb"]  # where the memory is (the tiles released at the close), all within the RSS
    assert memory["cache"] <= memory["cache_budget"] and memory["kept"] > 0 and memory["published"] > 0, memory
    assert memory["cache"] + memory["kept"] + memory["published"] < memory["rss"] == status["rss_mb"], memory
    a = TileStore.open(live)
    assert_same_twin(a, offline(tiny_ds, ref))
    # the watcher holds the newest bake of every fused tile
    baked = {f"{t[0]}_{t[1]}": a.baked_version(t) for t in a.tiles if a.baked_version(t)}
    assert {k: v["version"] for k, v in watcher.tiles.items() if v["version"]} == baked
    assert len(watcher.tiles) == len(a.tiles)  # and the map's prior of the others (version 0)
    for k in baked:
        assert (tmp_path / "watch" / f"{k}.glb").read_bytes()[:4] == b"glTF"
    # and a tileset over them, placed as the store's map says, leaves at the versions the watcher holds
    ts = json.loads((tmp_path / "watch" / "tileset.json").read_text())
    assert tileset["placed"] and ts["root"]["transform"] == [float(x) for x in root_transform(a).T.reshape(-1)]
    nodes, leaves = [ts["root"]], {}
    while nodes:
        n = nodes.pop()
        nodes += n.get("children", [])
        assert (tmp_path / "watch" / n["content"]["uri"]).exists()
        if not n.get("children"):  # tiles/<i>_<j>_v<version>.glb
            tile, version = n["content"]["uri"].removeprefix("tiles/").removesuffix(".glb").rsplit("_v", 1)
            assert int(version) == n["extras"]["version"]
            leaves[tile] = n["extras"]["version"]
    assert leaves == {k: v["version"] for k, v in watcher.tiles.items()}
    # in the codecs export writes, and as CesiumGS's validator and the glTF-Validator take them
    assert ts["asset"]["extras"]["textures"] == "ktx2" and ts["asset"]["extras"]["meshes"] == "meshopt"
    report = validate_3dtiles(tmp_path / "watch" / "tileset.json")
    assert report["errors"] == 0 and not report["found"], report
    assert not gltf_findings(sorted((tmp_path / "watch").glob("*/*.glb")), ktx2=True)


def test_a_raw_robot_is_self_calibrated_live_as_offline(tiny_ds, tiny_store):
    """A robot sending its frames as recorded (``--raw``: no exposure_ev) is self-calibrated in the worker, frame by
    frame as reconstruct does it (which primes its vignetting first; here it does not, as a live worker cannot)."""
    live, ref = tiny_store("live"), tiny_store("ref")
    ep = f"tcp/127.0.0.1:{free_port()}"
    (live.parent / "p.toml").write_text("[service]\n" + EVERY_FRAME + EXACT_POSES)
    worker = start("worker", "--store", str(live), "--listen", ep, "--idle-exit", "4", "--params",
                   str(live.parent / "p.toml"), "--json")
    wait_ready(worker)
    robot = start("robot", str(tiny_ds), "--robot", "r1", "--frames", "0:20", "--rate", "10", "--colour", "png",
                  "--raw", "--connect", ep, "--json")
    assert finish(robot)[-1]["frames_sent"] == 20
    status = finish(worker)[-1]
    assert status["frames_fused"] == 20 and status["rejects"] == {}, status
    assert status["robots"]["r1"]["exposure"]["source"] in ("estimated", "held")
    params = Params(dataset=DatasetParams(photometric=False), exposure=ExposureParams(prime_frames=0),
                    registration=RegistrationParams(enabled=False))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got = reconstruct(tiny_ds, TileStore.open(ref, "r+"), params, FuseRun(robot="r1", frames=range(20)))
    assert got["exposure"]["estimated"] > 10  # most: a tiny frame shares too little with the twin at times (held)
    assert_same_twin(TileStore.open(live), TileStore.open(ref))
    shown = TileStore.open(live).attrs["shown_exposure"]  # shown at the frames' median exposure, as offline
    assert shown["frames"] == 20 and abs(shown["ev"] - got["shown_ev"]) <= LIVE_STEP_EV


def test_overload_drops_are_counted(tiny_ds, tiny_store, tmp_path):
    (tmp_path / "p.toml").write_text("[service]\nqueue = 2\nbake_every_s = 60.0\n")
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    worker = start("worker", "--store", str(tiny_store()), "--listen", ep, "--idle-exit", "3", "--params",
                   str(tmp_path / "p.toml"), "--json")
    wait_ready(worker)
    time.sleep(4)  # longer than --idle-exit: a worker no robot has reached yet waits for one (a robot may start late)
    assert worker.poll() is None
    # (--keep-mb 0: each frame sent once, so that the drops stay dropped)
    robot = start("robot", str(tiny_ds), "--robot", "fast", "--rate", "max", "--connect", ep, "--json", "--keep-mb",
                  "0")
    assert finish(robot)[-1]["frames_sent"] == 30
    s = finish(worker)[-1]
    assert s["frames_received"] == 30, s  # BLOCK: nothing lost in transit
    assert s["drops"].get("queue_full", 0) > 0, s
    assert s["state"] == "shedding" and len(s["load_average"]) == 3  # it said so: frames dropped in the last 10 s
    assert s["frames_fused"] + sum(s["drops"].values()) + sum(s["rejects"].values()) == 30, s


def test_a_robot_sends_its_dropped_frames_again_until_a_commit_holds_them(tiny_ds, tiny_store, tmp_path):
    """Frames a full queue dropped are not lost: the robot keeps every frame until the worker's acks say a written
    checkpoint holds it, and sends again what they do not; the worker counts the resends, and a resend of a frame it
    has as known (never a duplicate reject). The twin then holds every frame, each once."""
    (tmp_path / "p.toml").write_text("[service]\nqueue = 2\ncommit_every_s = 0.5\n" + EXACT_POSES)
    ep = f"tcp/127.0.0.1:{free_port()}"
    live = tiny_store("live")
    worker = start("worker", "--store", str(live), "--listen", ep, "--idle-exit", "2", "--params",
                   str(tmp_path / "p.toml"), "--json")
    wait_ready(worker)
    robot = start("robot", str(tiny_ds), "--robot", "fast", "--rate", "max", "--connect", ep, "--json",
                  "--resend-after", "1", "--colour", "png")
    acks = finish(robot)[-1]["acks"]
    s = finish(worker)[-1]
    assert s["drops"].get("queue_full", 0) > 0, s  # the queue did overflow
    assert acks["unacked"] == 0 and acks["held"] == 30 and acks["resent"] >= s["drops"]["queue_full"], acks
    assert s["resends"]["received"] == acks["resent"] and s["rejects"] == {}, s
    store = TileStore.open(live)
    held = set().union(*(set().union(*store.load_state(t).log.frames.values()) for t in store.tiles))
    assert held == set(range(30))
    assert_same_twin(store, offline(tiny_ds, tiny_store("ref")), rtol=1e-5)


def test_sigkill_then_resume_fuses_each_frame_once(tiny_ds, tiny_store):
    live, ref = tiny_store("live"), tiny_store("ref")
    # (queue_s 0: the robot sent again replays at full speed, and every frame must reach the store)
    (live.parent / "p.toml").write_text("[service]\nbake_every_s = 0.5\ncommit_every_s = 0.5\nqueue_s = 0.0\n"
                                        + EXACT_POSES)
    ep = f"tcp/127.0.0.1:{free_port()}"
    args = ["worker", "--store", str(live), "--listen", ep, "--params", str(live.parent / "p.toml"), "--json"]
    worker = start(*args)
    wait_ready(worker)
    robot = start("robot", str(tiny_ds), "--robot", "r1", "--rate", "5", "--colour", "png", "--connect", ep, "--json")
    with zenoh.open(zenoh_config("peer", [ep])) as session:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:  # kill once something is checkpointed and frames are still coming
            replies = [r.ok for r in session.get(KEYS.status("worker"), timeout=2) if r.ok]
            s = msgpack.unpackb(replies[0].payload.to_bytes()) if replies else {}
            on_disk = TileStore.open(live)
            committed = sum(on_disk.state_info(t).get("frames", 0) for t in on_disk.tiles)
            if committed > 0 and 5 <= s.get("frames_fused", 0) < 27:
                break
            time.sleep(0.2)
        else:
            pytest.fail(f"worker never reached a checkpoint mid-stream: {s}")
    worker.send_signal(signal.SIGKILL)
    worker.wait(10)
    robot.kill()
    robot.wait(10)
    fused_before = sum(TileStore.open(live).state_info(t).get("frames", 0) for t in TileStore.open(live).tiles)
    assert fused_before > 0
    worker = start(*args[:-1], "--idle-exit", "3", "--json")
    assert wait_ready(worker)["tiles_resumed"] > 0
    robot = start("robot", str(tiny_ds), "--robot", "r1", "--rate", "max", "--colour", "png", "--connect", ep, "--json")
    assert finish(robot)[-1]["frames_sent"] == 30
    s = finish(worker)[-1]
    # the tiles that had checkpointed a frame before the kill skipped it (a frame whose every tile had it is a
    # duplicate reject; checkpoints commit tile by tile, so a frame may be in some of its tiles only)
    assert s["tile_frames_replayed"] > 0, s
    reopened = TileStore.open(live)
    assert reopened.dirty_tiles() == []
    assert_same_twin(reopened, offline(tiny_ds, ref))


# -- the worker in this process, fed hostile input through a real zenoh session -------------------------------------
@pytest.fixture(scope="module")
def live(_tiny_store, tiny_ds, tmp_path_factory):
    import shutil

    path = tmp_path_factory.mktemp("live") / "twin.zarr"
    shutil.copytree(_tiny_store, path)
    with worker_in_process(path, status_every_s=0.2) as (worker, cs, _):
        time.sleep(0.5)
        yield worker, cs, tiny_ds, path


def settle(worker: Worker, received: int, timeout_s: float = 30) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if worker.stats.received >= received and worker.inbox.empty():
            time.sleep(0.2)  # the frame taken off the queue is being handled
            return
        time.sleep(0.05)
    raise AssertionError(f"worker received {worker.stats.received} of {received}")


def good(ds: IcparkDataset, i: int, robot: str = "r1", **kw) -> bytes:
    f = ds.frame(i)
    T = kw.pop("T", f.T_wc)
    header = FrameHeader(kw.pop("site", "demo"), kw.pop("floor", "B1"), robot, kw.pop("seq", i), **kw)
    return encode_frame(header, T, ds.K, f.rgb, (f.depth * 1000).astype(np.uint16),
                        colour_codec="png")


def test_hostile_messages_are_counted_and_the_worker_keeps_serving(live):
    worker, cs, tiny_ds, path = live
    ds = IcparkDataset(tiny_ds)
    far = ds.pose(0).copy()
    far[:3, 3] = (5000.0, 0.0, 1.5)
    nan = pack({**msgpack.unpackb(good(ds, 1)), "T_wc": [float("nan")] * 16})
    cases = [
        ("frames/r1", b"\x00garbage", "not_msgpack"), ("frames/r1", good(ds, 1)[:500], "not_msgpack"),
        ("frames/r1", nan, "bad_pose"), ("frames/r1", good(ds, 2, T=far), "pose_outside_map"),
        ("frames/r1", good(ds, 3, floor="B2"), "wrong_floor"), ("frames/r2", good(ds, 4), "robot_mismatch"),
        ("frames/r1", pack({**msgpack.unpackb(good(ds, 5)), "schema": "parkingtwin.frame/2"}), "schema"),
        ("frames/r1", pack({**msgpack.unpackb(good(ds, 6)), "width": 4000, "height": 4000}), "oversize"),
        ("frames/r1", good(ds, 7, map_sha256="0" * 64), "wrong_map"),  # recorded on another map
        ("frames/r1", good(ds, 8, map_level="2"), "wrong_map"),  # or on another level of it
        ("frames/r1", good(ds, 9, map_sha256="not-a-hash"), "bad_type"),
    ]
    before = dict(worker.stats.rejects)
    r0 = worker.stats.received
    for key, data, _ in cases:
        cs.put(f"{KEYS.base}/{key}", data, congestion_control=zenoh.CongestionControl.BLOCK)
    cs.put(KEYS.frames("r1"), good(ds, 10), congestion_control=zenoh.CongestionControl.BLOCK)
    cs.put(KEYS.frames("r1"), good(ds, 10), congestion_control=zenoh.CongestionControl.BLOCK)  # duplicate seq
    settle(worker, r0 + len(cases) + 2)
    got = {k: v - before.get(k, 0) for k, v in worker.stats.rejects.items()}
    for _, _, reason in cases:
        assert got.get(reason, 0) >= 1, (reason, got, worker.stats.last_reject)
    assert got.get("duplicate") == 1 and "internal_error" not in got
    assert (("r1", 10) in worker.session_log)
    # the good frame was fused; the store opens and every committed state loads
    time.sleep(0.8)
    store = TileStore.open(path)
    assert sum(store.state_info(t).get("frames", 0) for t in store.tiles) >= 1
    for t in store.tiles:
        store.load_state(t)


@settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
@given(
    st.one_of(
        st.binary(max_size=3000),
        st.dictionaries(
            st.sampled_from(["schema", "site", "floor", "robot", "seq", "T_wc", "K", "width", "colour", "depth"]),
            st.one_of(
                st.integers(-10, 10),
                st.floats(),
                st.text(max_size=8),
                st.binary(max_size=40),
                st.lists(st.floats(), max_size=17),
            ),
            max_size=10,
        ).map(pack),
    )
)
def test_fuzzed_payloads_over_zenoh_are_rejected(live, payload):
    worker, cs, _, _ = live
    r0, rej0, fused0 = worker.stats.received, sum(worker.stats.rejects.values()), worker.stats.fused
    cs.put(KEYS.frames("fuzz"), payload, congestion_control=zenoh.CongestionControl.BLOCK)
    settle(worker, r0 + 1)
    assert sum(worker.stats.rejects.values()) == rej0 + 1 and worker.stats.fused == fused0
    assert "internal_error" not in worker.stats.rejects, worker.stats.last_reject


def test_late_joiner_queries_tiles_and_manifest(live):
    worker, cs, tiny_ds, _ = live
    ds = IcparkDataset(tiny_ds)
    r0 = worker.stats.received
    for i in range(20, 24):
        cs.put(KEYS.frames("late"), good(ds, i, robot="late"), congestion_control=zenoh.CongestionControl.BLOCK)
    settle(worker, r0 + 4)
    end = time.monotonic() + 30
    while (worker.pending or worker.cache.dirty) and time.monotonic() < end:  # until checkpointed ...
        time.sleep(0.1)
    assert worker.wait_baked(30)  # ... and baked and published
    replies = [r.ok for r in cs.get(KEYS.tile("*"), timeout=10) if r.ok is not None]
    tiles = {decode_tile(r.payload.to_bytes())["tile"]: decode_tile(r.payload.to_bytes()) for r in replies}
    manifest = msgpack.unpackb([r.ok for r in cs.get(KEYS.manifest, timeout=5) if r.ok][0].payload.to_bytes())
    baked = {k for k, e in manifest["tiles"].items() if e["baked"]}
    assert baked and set(tiles) == set(manifest["tiles"])  # every tile: the baked ones and the map's prior of the rest
    for k, u in tiles.items():
        assert u["version"] == (manifest["tiles"][k]["baked"] or 0) and u["glb"][:4] == b"glTF"
        assert (u["frames"] > 0) == (k in baked)
    missing = list(cs.get(KEYS.tile("99_99"), timeout=5))
    assert missing and missing[0].err is not None
    assert msgpack.unpackb(missing[0].err.payload.to_bytes())["error"] == "not_found"
    status = json.loads(json.dumps(msgpack.unpackb([r.ok for r in cs.get(KEYS.status("worker"), timeout=5)
                                                    if r.ok][0].payload.to_bytes())))
    assert status["frames_fused"] >= 4 and "late" in status["robots"]
    occ = msgpack.unpackb([r.ok for r in cs.get(KEYS.occupancy, timeout=5) if r.ok][0].payload.to_bytes())
    assert occ["kind"] == "snapshot" and set(occ["spaces"]) == {s["id"] for s in worker.store.spaces()}
    assert sum(occ["counts"].values()) == len(occ["spaces"])


def test_reset_publishes_a_tombstone_and_the_watcher_drops_the_tile(live, tmp_path):
    worker, cs, tiny_ds, path = live
    watcher = Watcher(cs, KEYS, tmp_path / "w").start()
    watcher.poll(1.0)
    assert watcher.tiles, "nothing baked yet"
    key = sorted(watcher.tiles)[0]
    replies = list(cs.get(KEYS.reset(key), timeout=5))
    assert replies[0].ok is not None
    end = time.monotonic() + 20
    while key in watcher.tiles and time.monotonic() < end:
        watcher.poll(0.2)
    watcher.close()
    assert key not in watcher.tiles and not (tmp_path / "w" / f"{key}.glb").exists()
    store = TileStore.open(path)
    assert store.read_baked(tuple(int(x) for x in key.split("_"))) is None
    assert store.state_info(tuple(int(x) for x in key.split("_")))["frames"] == 0
    assert list(cs.get(KEYS.reset("77_77"), timeout=5))[0].err is not None


@pytest.mark.parametrize("flags, fragment", [
    (["--robot", "robot 1!"], "--robot: 'robot 1!' is not 1-64 characters"),
    (["--robot", "r1", "--site", "a/b"], "--site: 'a/b' is not"),
    (["--robot", "r1", "--frames", "30:10"], "--frames: '30:10' is empty or negative"),
    (["--robot", "r1", "--frames", "50:60"], "--frames: 50:60 reaches past the dataset's 30 frames"),
    (["--robot", "r1", "--rate", "-3"], "--rate: '-3' is not a number of frames per second from 0.001"),
])
def test_robot_flags_are_checked(tiny_ds, capsys, flags, fragment):
    from parkingtwin.cli import main

    ep = f"tcp/127.0.0.1:{free_port()}"
    assert main(["robot", str(tiny_ds), *flags, "--connect", ep, "--wait", "1", "--json"]) == 2
    err = [x for x in capsys.readouterr().err.strip().splitlines() if not x.startswith("warning:")]
    assert len(err) == 1 and fragment in err[0], err


def test_forged_tile_updates_are_refused_by_watchers(live, tmp_path):
    from parkingtwin.service.messages import TileHeader, encode_tile

    worker, cs, tiny_ds, _ = live
    ds = IcparkDataset(tiny_ds)
    r0 = worker.stats.received
    cs.put(
        KEYS.frames("forge-test"), good(ds, 20, robot="forge-test"), congestion_control=zenoh.CongestionControl.BLOCK
    )
    settle(worker, r0 + 1)
    end = time.monotonic() + 30
    while (worker.pending or worker.cache.dirty) and time.monotonic() < end:  # until checkpointed ...
        time.sleep(0.1)
    assert worker.wait_baked(60)  # ... and baked and published: no real update of the tile comes after this
    w = Watcher(cs, KEYS, tmp_path / "tiles").start()
    w.poll(1.0)
    key, real = next(iter(sorted(w.tiles.items())))
    glb = (tmp_path / "tiles" / f"{key}.glb").read_bytes()
    r0 = w.rejects
    forged = [encode_tile(TileHeader("demo", "B1", key, real["version"] + 999_999, 1, real["bounds"],
                                     worker=worker.name), glb),
              encode_tile(TileHeader("demo", "B1", key, real["version"] + 1, 1, real["bounds"], worker="intruder"),
                          None)]
    for payload in forged:
        cs.put(KEYS.tile(key), payload)
        time.sleep(0.3)
        w.poll(0.5)
    assert w.tiles[key]["version"] == real["version"] and (tmp_path / "tiles" / f"{key}.glb").exists()
    assert w.rejects == r0 + 2
    w.close()


def _baked_and_followed(live, tmp_path, frame: int, robot: str):
    """A frame fused and baked by the live worker: a tile it baked (its key, manifest entry and whole GLB), and a
    watcher and a gateway following that tile's key that have not seen it yet (no start(): no query)."""
    from parkingtwin.service.dashboard import Gateway

    worker, cs, tiny_ds, _ = live
    r0 = worker.stats.received
    cs.put(KEYS.frames(robot), good(IcparkDataset(tiny_ds), frame, robot=robot),
           congestion_control=zenoh.CongestionControl.BLOCK)
    settle(worker, r0 + 1)
    assert worker.wait_baked(60)
    key, entry = next((k, e) for k, e in sorted(worker.manifest.items()) if e["baked"])
    glb = decode_tile(next(r.ok for r in cs.get(KEYS.tile(key), timeout=10) if r.ok).payload.to_bytes())["glb"]
    w, gw = Watcher(cs, KEYS, tmp_path / "w"), Gateway(cs, KEYS)
    w.sub = cs.declare_subscriber(KEYS.tile(key), lambda s: w._offer(str(s.key_expr), s.payload.to_bytes()))
    gw._subs = [cs.declare_subscriber(KEYS.tile(key), gw._on_tile)]
    return key, entry, glb, w, gw


def test_a_watcher_that_missed_the_version_a_texture_update_patches_asks_for_the_tile(live, tmp_path):
    from parkingtwin.service.messages import TileHeader, encode_tile
    from parkingtwin.tiles.glb_bytes import part_images

    worker, cs = live[:2]
    key, entry, glb, w, gw = _baked_and_followed(live, tmp_path, 5, "tex-test")
    floor = f"{key}_floor"
    image = part_images(glb)[floor]
    time.sleep(0.3)
    header = TileHeader("demo", "B1", key, entry["baked"] + 1, 1, entry["bounds"], worker=worker.name)
    cs.put(KEYS.tile(key), encode_tile(header, None, textures={floor: image}, base=entry["baked"]))
    end = time.monotonic() + 10
    while (key not in w.tiles or key not in gw.tiles) and time.monotonic() < end:
        w.poll(0.5)
    # the update could not be applied to nothing: each asked the tile's worker for the whole tile and took it
    assert w.tiles[key]["version"] == entry["baked"] and w.rejects == 0
    assert part_images((tmp_path / "w" / f"{key}.glb").read_bytes())[floor] == image
    assert gw.tiles[key]["version"] == entry["baked"] and gw.tile_texture(key, floor) == image and gw.rejects == 0
    w.close()
    gw.close()


def test_a_tile_whose_writer_is_gone_is_taken_from_its_new_owner(live, tmp_path):
    from parkingtwin.service.messages import TileHeader, encode_tile

    worker, cs = live[:2]
    key, entry, glb, w, gw = _baked_and_followed(live, tmp_path, 6, "own-test")
    token = cs.liveliness().declare_token(KEYS.status("w-old"))  # the tile's first writer, alive
    time.sleep(0.5)

    def put(version: int, writer: str) -> None:
        cs.put(KEYS.tile(key), encode_tile(TileHeader("demo", "B1", key, version, 1, entry["bounds"], worker=writer),
                                           glb), congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.3)
        w.poll(0.5)

    put(10_000, "w-old")
    put(10_001, worker.name)  # another worker's update of a tile whose writer is alive: refused
    assert w.tiles[key]["worker"] == gw.tiles[key]["worker"] == "w-old" and w.rejects == gw.rejects == 1
    token.undeclare()  # its writer is gone (killed): the new owner's versions are taken, lower as they are
    time.sleep(0.5)
    put(entry["baked"], worker.name)
    assert (w.tiles[key]["worker"], w.tiles[key]["version"]) == (worker.name, entry["baked"]) and w.rejects == 1
    assert (gw.tiles[key]["worker"], gw.tiles[key]["version"]) == (worker.name, entry["baked"]) and gw.rejects == 1
    w.close()
    gw.close()


def test_robot_refuses_a_worker_of_another_map(tiny_ds, fresh_store):
    """A dataset recorded on one lot is not sent to a worker whose store holds another (its manifest says which)."""
    store = fresh_store("london")
    with worker_in_process(store.path, status_every_s=0.2) as (worker, _, ep):
        proc = start("robot", str(tiny_ds), "--robot", "r1", "--rate", "max", "--connect", ep)
        _, err = proc.communicate(timeout=90)
        assert proc.returncode == 2, err[-2000:]
        assert "another map" in err and err.strip().count("\n") == 0
        assert worker.stats.received == 0


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
def test_a_dead_bake_thread_ends_the_worker(tiny_store, tiny_ds):
    """The bake and committer threads catch their own errors; if one dies anyway, the worker's loop stops with an
    error naming it within a status period, instead of serving on without baking."""
    import zenoh

    from parkingtwin.params import Params, ServiceParams
    from parkingtwin.service.session import zenoh_config

    params = Params(service=ServiceParams(bake_every_s=0.2, status_every_s=0.2))
    with zenoh.open(zenoh_config("peer")) as s:
        worker = Worker(s, TileStore.open(tiny_store(), "r+"), "demo", "B1", WorkerOptions(params=params)).start()

        def die(tiles):
            raise SystemExit("injected")

        worker.baker._bake = die
        errors = []

        def run():
            try:
                worker.run(threading.Event())
            except RuntimeError as exc:
                errors.append(str(exc))

        t = threading.Thread(target=run, daemon=True)
        t.start()
        ds = IcparkDataset(tiny_ds)
        worker.inbox.put("r1", 1, lambda: (time.time(), KEYS.frames("r1"), good(ds, 0)))
        t.join(10)
        assert not t.is_alive() and errors and "bake thread stopped" in errors[0]
        worker.close()


def test_watch_ends_when_its_folder_goes(tiny_store, tiny_ds, tmp_path):
    """`watch` whose output folder is removed under it exits 1 with one line within 10 s of the next update."""
    import shutil

    out = tmp_path / "tiles"
    with worker_in_process(tiny_store(), status_every_s=0.2) as (worker, cs, ep):
        proc = start("watch", "--out", str(out), "--connect", ep, "--json")
        end = time.monotonic() + 30
        while not list(out.glob("*.glb")) and time.monotonic() < end:  # the priors of every tile, at once
            time.sleep(0.1)
        assert list(out.glob("*.glb"))
        shutil.rmtree(out)
        ds = IcparkDataset(tiny_ds)
        for i in range(3):
            cs.put(KEYS.frames("r1"), good(ds, i), congestion_control=zenoh.CongestionControl.BLOCK)
        t0 = time.monotonic()
        _, err = proc.communicate(timeout=40)
        assert proc.returncode == 1 and f"cannot write into {out}" in err and "Traceback" not in err
        assert time.monotonic() - t0 < 40


def test_assemble_every_ends_when_its_store_goes(tiny_store, tmp_path):
    import shutil

    store = tiny_store("gone")
    proc = start("assemble", str(store), "--out", str(tmp_path / "f.glb"), "--every", "0.02", "--json")
    assert proc.stdout.readline().startswith("{")  # the first round
    shutil.rmtree(store)
    t0 = time.monotonic()
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 1 and "round 2 failed" in err and "Traceback" not in err
    assert time.monotonic() - t0 < 10

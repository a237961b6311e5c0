"""Access control under deploy/router.json5: a router (Python session) with user/password authentication; robots may
only put frames, dashboards may only subscribe to and query tiles, manifest and status."""

import json
import os
import time
from pathlib import Path

import psutil
import pytest
import zenoh
from svc_helpers import start, wait_ready

from parkingtwin.service.session import free_port, zenoh_config

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
USERS = dict(line.split(":", 1) for line in (DEPLOY / "zenoh-users.example.txt").read_text().split())


@pytest.fixture(scope="module")
def router():
    ep = f"tcp/127.0.0.1:{free_port()}"
    proc = start("router", "--config", str(DEPLOY / "router.json5"), "--listen", ep, "--users",
                 str(DEPLOY / "zenoh-users.example.txt"), "--json")
    wait_ready(proc)
    yield ep
    proc.terminate()
    proc.wait(10)


def client(ep: str, user: str | None):
    return zenoh.open(zenoh_config("client", [ep], user=user, password=USERS.get(user)))


def test_only_robots_put_frames_and_only_the_worker_puts_tiles(router):
    frames, tiles = [], []
    with client(router, "worker") as w, client(router, "dashboard") as d, client(router, "robot-1") as r:
        w.declare_subscriber("parkingtwin/demo/B1/frames/*", lambda s: frames.append(s.payload.to_bytes()))
        d.declare_subscriber("parkingtwin/demo/B1/tiles/*", lambda s: tiles.append(s.payload.to_bytes()))
        time.sleep(0.5)
        r.put("parkingtwin/demo/B1/frames/robot-1", b"robot")
        d.put("parkingtwin/demo/B1/frames/robot-1", b"dashboard")
        r.put("parkingtwin/demo/B1/tiles/0_0", b"robot")
        w.put("parkingtwin/demo/B1/tiles/0_0", b"worker")
        time.sleep(1.0)
    assert frames == [b"robot"]
    assert tiles == [b"worker"]


def test_sessions_without_credentials_are_refused(router):
    with pytest.raises(zenoh.ZError):
        client(router, None)
    with pytest.raises(zenoh.ZError):
        zenoh.open(zenoh_config("client", [router], user="robot-1", password="wrong"))


def test_a_robot_puts_and_declares_only_as_itself(router):
    frames, alive = [], []
    with client(router, "worker") as w, client(router, "robot-1") as r1:
        w.declare_subscriber("parkingtwin/demo/B1/frames/*", lambda s: frames.append(str(s.key_expr)))
        w.liveliness().declare_subscriber("parkingtwin/demo/B1/frames/*",
                                          lambda s: alive.append((str(s.key_expr), str(s.kind))))
        time.sleep(0.5)
        r1.put("parkingtwin/demo/B1/frames/robot-2", b"impersonation")
        r1.put("parkingtwin/demo/B1/frames/robot-1", b"own")
        foreign = r1.liveliness().declare_token("parkingtwin/demo/B1/frames/robot-2")
        own = r1.liveliness().declare_token("parkingtwin/demo/B1/frames/robot-1")
        time.sleep(1.0)
        foreign.undeclare()
        own.undeclare()
    assert frames == ["parkingtwin/demo/B1/frames/robot-1"]
    assert {k for k, _ in alive} == {"parkingtwin/demo/B1/frames/robot-1"}


def test_dashboards_never_see_camera_frames(router):
    seen, tiles = [], []
    with client(router, "dashboard") as d, client(router, "robot-1") as r, client(router, "worker") as w:
        d.declare_subscriber("parkingtwin/demo/B1/frames/*", lambda s: seen.append(s.payload.to_bytes()))
        d.declare_subscriber("parkingtwin/demo/B1/tiles/*", lambda s: tiles.append(s.payload.to_bytes()))
        w.declare_subscriber("parkingtwin/demo/B1/frames/*", lambda s: None)
        time.sleep(0.5)
        r.put("parkingtwin/demo/B1/frames/robot-1", b"a camera frame")
        w.put("parkingtwin/demo/B1/tiles/0_0", b"a tile")
        time.sleep(1.0)
    assert seen == [] and tiles == [b"a tile"]


def test_only_workers_hand_frames_over_and_dashboards_never_see_them(router):
    """A hand-off (a kept camera frame one worker gives another after a partition) is a worker's key: a robot cannot
    inject frames there under another robot's name, and a dashboard cannot read it."""
    got, seen = [], []
    with client(router, "worker") as w, client(router, "worker") as peer, client(router, "robot-1") as r, \
            client(router, "dashboard") as d, client(router, "dashboard") as d2:
        w.declare_subscriber("parkingtwin/demo/B1/handoff/wa/*", lambda s: got.append(s.payload.to_bytes()))
        d.declare_subscriber("parkingtwin/demo/B1/handoff/**", lambda s: seen.append(s.payload.to_bytes()))
        time.sleep(0.5)
        r.put("parkingtwin/demo/B1/handoff/wa/robot-2", b"robot")
        d2.put("parkingtwin/demo/B1/handoff/wa/robot-2", b"dashboard")  # (d's own put would reach d in-process)
        peer.put("parkingtwin/demo/B1/handoff/wa/robot-2", b"worker")
        time.sleep(1.0)
    assert got == [b"worker"] and seen == []


def test_a_robot_asks_only_what_the_workers_hold_of_its_own_frames(router):
    """The acks (which of a robot's frames a worker's written checkpoints hold) answer only the robot they are of:
    robot-1 gets its own, not robot-2's, and a dashboard neither."""
    from parkingtwin.service.keys import EVERY_WORKER

    def answers(session, robot: str) -> list[bytes]:
        return [r.ok.payload.to_bytes() for r in session.get(f"parkingtwin/demo/B1/acks/{robot}", timeout=2,
                                                             **EVERY_WORKER) if r.ok is not None]

    def answer(query):
        query.reply(str(query.key_expr), str(query.key_expr).rsplit("/", 1)[-1].encode())

    with client(router, "worker") as w, client(router, "robot-1") as r1, client(router, "dashboard") as d:
        queryable = w.declare_queryable("parkingtwin/demo/B1/acks/*", answer)
        time.sleep(0.5)
        own, other, dash = answers(r1, "robot-1"), answers(r1, "robot-2"), answers(d, "robot-1")
        queryable.undeclare()
    assert own == [b"robot-1"] and other == [] and dash == []


@pytest.mark.parametrize("mode", ["peer", "router"])
def test_without_a_config_sessions_listen_on_loopback_only(mode):
    conf = zenoh_config(mode)
    want = "tcp/127.0.0.1:7447" if mode == "router" else "tcp/127.0.0.1:0"
    assert json.loads(conf.get_json("listen/endpoints")) == [want]
    if mode == "router":  # the router's default port may be taken on a CI host: the same address, any port
        conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{free_port()}"]))
    with zenoh.open(conf):
        time.sleep(0.3)
        listening = [c.laddr.ip for c in psutil.Process(os.getpid()).net_connections("tcp") if c.status == "LISTEN"]
    assert listening and set(listening) == {"127.0.0.1"}


@pytest.mark.parametrize("command", ["worker", "robot", "ros-robot", "watch", "dashboard", "router", "ros-play"])
def test_no_command_scouts_the_network_unless_asked(command, tmp_path):
    """zenoh's multicast scouting (UDP to the whole local network) is off for every command unless --scout or the
    config file turns it on; before, a worker started without --listen or --connect kept it on. And nothing is
    bound on a UDP port while it is off."""
    from parkingtwin.cli import build_parser
    from parkingtwin.service.session import config_from_args

    parser = build_parser()
    needs = {"worker": ["--store", "x"], "robot": ["ds", "--robot", "r1"], "ros-robot": ["--robot", "r1"],
             "watch": ["--out", "x"],
             "dashboard": [], "router": [], "ros-play": ["bag"]}[command]
    enabled = [json.loads(config_from_args(parser.parse_args([command, *needs, *extra])).get_json(
        "scouting/multicast/enabled")) for extra in ([], ["--scout"])]
    assert enabled == [False, True]
    on = tmp_path / "on.json5"
    on.write_text('{scouting: {multicast: {enabled: true}}}')
    assert json.loads(config_from_args(parser.parse_args([command, *needs, "--config", str(on)])).get_json(
        "scouting/multicast/enabled"))
    if command == "worker":
        with zenoh.open(config_from_args(parser.parse_args([command, *needs]))):
            time.sleep(0.3)
            udp = [c for c in psutil.Process(os.getpid()).net_connections("udp")]
        assert udp == []

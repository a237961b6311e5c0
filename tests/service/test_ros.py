"""A robot's ROS 2 topics on zenoh (rmw_zenoh and zenoh-bridge-ros2dds keys, CDR payloads) into the worker."""

from __future__ import annotations

import time

import numpy as np
import pytest
from svc_helpers import finish, start, wait_ready, worker_in_process

from parkingtwin.bags.dataset import BagOptions
from parkingtwin.bags.topics import Camera
from parkingtwin.bags.write import BagEncoding, write_bag
from parkingtwin.service.keys import Keys
from parkingtwin.service.ros import KeyStyle, RosBridge, RosNaming, ros_key, type_from_key


@pytest.fixture(scope="module")
def zed_bag(tiny_ds, tmp_path_factory):
    encoding = BagEncoding(camera="zed", storage="mcap", colour="jpeg", depth="32FC1", depth_skew_ms=3.0)
    got = write_bag(tiny_ds, tmp_path_factory.mktemp("ros") / "zed", encoding)
    return got["bag"], got["bag"] + ".world_from_odom.txt"


def test_key_conventions():
    k = ros_key(KeyStyle.RMW_ZENOH, "/zed/zed_node/odom", "nav_msgs/msg/Odometry", 7, "RIHS01_ab")
    assert k == "7/zed/zed_node/odom/nav_msgs::msg::dds_::Odometry_/RIHS01_ab"
    assert type_from_key(k) == "nav_msgs/msg/Odometry"
    assert ros_key(KeyStyle.BRIDGE, "/tf") == "tf" and type_from_key("tf") is None


@pytest.mark.parametrize("keys", ["rmw_zenoh", "bridge"])
def test_live_topics_fuse_every_frame(zed_bag, tiny_store, keys):
    """ros-play puts the bag's topics on zenoh as the robot's; ros-robot pairs and poses them; the worker fuses all."""
    bag, world = zed_bag
    with worker_in_process(tiny_store(), status_every_s=0.2) as (worker, _, ep):
        # an idle exit of 10 s: a player stalled for seconds by a loaded machine is not the end of its topics
        robot = start("ros-robot", "--robot", "r1", "--camera", "zed", "--keys", keys, "--world-from-odom", world,
                      "--idle-exit", "10", "--json", "--connect", ep)
        try:
            wait_ready(robot)
            player = start("ros-play", bag, "--keys", keys, "--speed", "1", "--json", "--connect", ep)
            played = finish(player)[-1]
            closed = finish(robot, 60)[-1]
        finally:
            robot.kill()
        assert played["sent"]["/zed/zed_node/rgb/image_rect_color/compressed"] == 30
        assert closed["sent"] == 30 and closed["rejects"] == {}
        assert closed["dropped"] == {}, closed["dropped"]  # every depth image was used (30 > the 30 held)
        end = time.monotonic() + 30
        while worker.stats.fused < 30 and time.monotonic() < end:
            time.sleep(0.1)
        assert worker.stats.fused == 30 and sum(worker.stats.rejects.values()) == 0


def test_hostile_and_unposed_messages_are_counted(tiny_store, tmp_path):
    """Garbage on the colour topic is a counted reject; an image that never gets a transform is a counted drop; the
    bridge goes on."""
    import zenoh

    from parkingtwin.service.session import free_port, zenoh_config

    ep = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config("peer", listen=[ep])) as a, zenoh.open(zenoh_config("peer", [ep])) as b:
        bridge = RosBridge(a, Keys("demo", "B1"), "r1", BagOptions(camera=Camera.ZED), RosNaming(KeyStyle.BRIDGE))
        bridge.pairer.tf_wait_s = 0.2
        time.sleep(0.5)
        b.put("zed/zed_node/rgb/image_rect_color/compressed", b"\x00\x01\x00\x00garbage")
        from parkingtwin.bags.write import RosMessages

        m = RosMessages(ros1=False)
        img = m.compressed(5 * 10**9, "cam", "jpeg", np.zeros(10, np.uint8).tobytes())
        b.put("zed/zed_node/rgb/image_rect_color/compressed", m.serialize(img, "sensor_msgs/msg/CompressedImage"))
        dep = m.image(5 * 10**9, "cam", np.zeros((2, 2), np.float32), "32FC1")
        b.put("zed/zed_node/depth/depth_registered", m.serialize(dep, "sensor_msgs/msg/Image"))
        end = time.monotonic() + 5
        while time.monotonic() < end and not bridge.pairer.dropped:
            bridge.step(0.1)
        status = bridge.status()
        bridge.close()
        assert sum(status["rejects"].values()) == 1 and status["sent"] == 0
        assert status["dropped"] == {"no transform at the image's stamp": 1}


def test_pairer_releases_in_order_and_keeps_nothing_used():
    """Colour and depth a few ms apart, tf a frame behind: every pair goes once, in order, and nothing used is
    counted as dropped however long the stream (more than the 30 images held)."""
    from parkingtwin.bags.dataset import BagOptions
    from parkingtwin.service.ros import LivePairer

    p = LivePairer(BagOptions(camera=Camera.ZED))
    p.camera = object()  # only needed to be set; poses come from tf
    q = np.array([0.0, 0.0, 0.0, 1.0])
    out = []
    for k in range(100):
        t = k * 33_333_333
        p.add_image("colour", t, "cam", f"c{k}")
        p.add_image("depth", t + 3_000_000, "cam", f"d{k}")
        if k:
            p.tf.add("odom", "cam", t - 33_333_333, (0.1 * k, 0, 1.5), q)
        out += p.ready()
    assert [c for _, c, _, _ in out] == [f"c{k}" for k in range(99)]
    assert [d for _, _, d, _ in out] == [f"d{k}" for k in range(99)]
    assert p.dropped == {}


def test_robot_replays_a_recording(zed_bag, tiny_store):
    """`parkingtwin robot BAG` publishes a recording's frames as it does a folder's: every one fused."""
    bag, world = zed_bag
    with worker_in_process(tiny_store(), status_every_s=0.2) as (worker, _, ep):
        sent = finish(start("robot", bag, "--robot", "r2", "--camera", "zed", "--world-from-odom", world, "--rate",
                            "max", "--json", "--connect", ep))[-1]
        assert sent["frames_sent"] == 30
        end = time.monotonic() + 30
        while worker.stats.fused < 30 and time.monotonic() < end:
            time.sleep(0.1)
        assert worker.stats.fused == 30


def test_camera_info_is_bounded_before_its_maps_and_followed_when_it_changes():
    """A CameraInfo of 12000 x 12000 with plumb_bob distortion once made 2.9 GB of undistortion maps and was kept for
    good: now it is refused (counted) before any map, and a camera that changes mid-stream is followed."""
    import dataclasses

    import psutil
    import zenoh

    from parkingtwin.bags.images import ImageFault
    from parkingtwin.bags.write import RosMessages
    from parkingtwin.camera import Intrinsics
    from parkingtwin.service.session import free_port, zenoh_config

    m = RosMessages(ros1=False)

    def info(K: Intrinsics, d: float = 0.0):
        msg = m.info(10**9, "cam", K)
        msg.d[:] = [d, 0, 0, 0, 0]
        return msg

    ep = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config("peer", listen=[ep])) as a:
        bridge = RosBridge(a, Keys("demo", "B1"), "r1", BagOptions(camera=Camera.ZED), RosNaming(KeyStyle.BRIDGE))
        rss = psutil.Process().memory_info().rss
        with pytest.raises(ImageFault, match="12000 x 12000"):
            bridge._camera_info(info(Intrinsics.zed(12000, 12000), d=0.1))
        assert bridge.pairer.camera is None and psutil.Process().memory_info().rss - rss < 200 * 2**20
        bridge._camera_info(info(Intrinsics.zed(64, 36), d=0.1))
        first = bridge.pairer.camera
        assert first.K.width == 64 and first.maps is not None
        bridge._camera_info(info(Intrinsics.zed(64, 36), d=0.1))  # the same again: kept as it is
        assert bridge.pairer.camera is first and bridge.camera_changes == 0
        bridge._camera_info(info(dataclasses.replace(Intrinsics.zed(128, 72)), d=0.05))  # a new resolution
        assert bridge.pairer.camera.K.width == 128 and bridge.status()["camera_changes"] == 1
        with pytest.raises(ImageFault):  # a bad one later changes nothing
            bridge._camera_info(info(Intrinsics.zed(12000, 12000)))
        assert bridge.pairer.camera.K.width == 128
        bridge.close()

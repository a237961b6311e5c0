"""The pieces of the recording reader: tf interpolation and chains, image encodings, CameraInfo, registration."""

from __future__ import annotations

import struct
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from parkingtwin.bags.images import ImageFault, camera_of, colour_of, depth_of
from parkingtwin.bags.register import register_depth
from parkingtwin.bags.tf import TransformBuffer, TransformMissing
from parkingtwin.bags.topics import Camera, select_topics
from parkingtwin.camera import Intrinsics


def _q(axis: str, deg: float) -> np.ndarray:
    return Rotation.from_euler(axis, deg, degrees=True).as_quat()


def test_tf_interpolates_between_samples_and_chains():
    buf = TransformBuffer()
    buf.add("odom", "base", 0, (0, 0, 0), _q("z", 0))
    buf.add("odom", "base", 1_000, (2, 0, 0), _q("z", 90))
    buf.add("base", "cam", 0, (0, 0, 1), _q("x", -90), static=True)
    T, ok = buf.lookup("odom", "cam", [500, 250, 2_000])
    assert ok.tolist() == [True, True, False]  # no extrapolation past the last sample
    assert np.allclose(T[0, :3, 3], [1, 0, 1])
    yaw = Rotation.from_matrix(T[0, :3, :3] @ Rotation.from_euler("x", -90, degrees=True).as_matrix().T)
    assert np.isclose(yaw.magnitude(), np.radians(45))
    inv, _ = buf.lookup("cam", "odom", [500])
    assert np.allclose(inv[0] @ T[0], np.eye(4))
    assert buf.moves("odom", "cam") and not buf.moves("base", "cam")


def test_tf_disconnected_names_both_roots_and_odometry_wins():
    buf = TransformBuffer()
    buf.add("odom", "base", 0, (0, 0, 0), _q("z", 0))
    buf.add("rig", "cam", 0, (0, 0, 0), _q("z", 0), static=True)
    with pytest.raises(TransformMissing, match="'cam' hangs under 'rig'.*'odom' under 'odom'"):
        buf.lookup("odom", "cam", [0])
    buf.add("odom", "base", 0, (5, 0, 0), _q("z", 0), source="/odom")
    buf.add("odom", "base", 0, (9, 0, 0), _q("z", 0))  # /tf after the odometry topic: ignored for this edge
    assert np.allclose(buf.lookup("odom", "base", [0])[0][0, :3, 3], [5, 0, 0])
    with pytest.raises(ValueError):
        buf.add("odom", "base", 1, (np.nan, 0, 0), _q("z", 0))


def _image(arr: np.ndarray, encoding: str, pad: int = 0, big: bool = False):
    h, w = arr.shape[:2]
    rows = arr.astype(arr.dtype.newbyteorder(">" if big else "<")).reshape(h, -1).view(np.uint8)
    data = np.concatenate([rows, np.zeros((h, pad), np.uint8)], 1).reshape(-1)
    return SimpleNamespace(height=h, width=w, encoding=encoding, is_bigendian=int(big), step=rows.shape[1] + pad,
                           data=data)


@pytest.mark.parametrize("encoding,conv", [("rgb8", None), ("bgr8", cv2.COLOR_RGB2BGR), ("rgba8", cv2.COLOR_RGB2RGBA),
                                           ("bgra8", cv2.COLOR_RGB2BGRA)])
def test_colour_encodings_with_padded_rows(encoding, conv):
    rgb = np.random.default_rng(1).integers(0, 256, (7, 5, 3), dtype=np.uint8)
    arr = cv2.cvtColor(rgb, conv) if conv is not None else rgb
    assert np.array_equal(colour_of(_image(arr, encoding, pad=3)), rgb)


def test_mono_and_depth_encodings():
    g = np.arange(12, dtype=np.uint8).reshape(3, 4)
    assert np.array_equal(colour_of(_image(g, "mono8"))[..., 1], g)
    mm = np.array([[0, 1500], [65535, 20]], np.uint16)
    assert np.allclose(depth_of(_image(mm, "16UC1", pad=2, big=True)), [[0, 1.5], [65.535, 0.02]])
    m = np.array([[np.nan, 2.5], [-1.0, np.inf]], np.float32)
    assert np.array_equal(depth_of(_image(m, "32FC1")), [[0, 2.5], [0, 0]])
    with pytest.raises(ImageFault, match="'yuv422'"):
        colour_of(_image(g, "yuv422"))
    with pytest.raises(ImageFault, match="holds"):
        colour_of(
            SimpleNamespace(height=10, width=10, encoding="rgb8", is_bigendian=0, step=30, data=np.zeros(29, np.uint8))
        )


def test_compressed_depth_as_image_transport_writes_it():
    d = np.array([[0.0, 1.0, 4.0, 9.5]], np.float32)
    qa, qb = 1100.0, -99.0
    inv = np.where(d > 0, qa / np.maximum(d, 1e-6) + qb, 0).round().astype(np.uint16)
    png = cv2.imencode(".png", inv)[1].tobytes()
    msg = SimpleNamespace(
        format="32FC1; compressedDepth png", data=np.frombuffer(struct.pack("<iff", 0, qa, qb) + png, np.uint8)
    )
    assert np.allclose(depth_of(msg), d, atol=9.5 ** 2 / qa)
    raw = cv2.imencode(".png", np.array([[0, 2500]], np.uint16))[1].tobytes()
    msg16 = SimpleNamespace(format="16UC1; compressedDepth", data=np.frombuffer(bytes(12) + raw, np.uint8))
    assert np.allclose(depth_of(msg16), [[0, 2.5]])
    with pytest.raises(ImageFault, match="RVL"):
        depth_of(SimpleNamespace(format="16UC1; compressedDepth rvl", data=np.zeros(20, np.uint8)))
    with pytest.raises(ImageFault, match="JPEG or PNG"):
        colour_of(SimpleNamespace(format="jpeg", data=np.zeros(50, np.uint8)))


def _info(model: str, d, K=(300.0, 300.0, 160.0, 120.0), size=(320, 240)):
    fx, fy, cx, cy = K
    return SimpleNamespace(k=[fx, 0, cx, 0, fy, cy, 0, 0, 1], d=list(d), distortion_model=model, width=size[0],
                           height=size[1], header=SimpleNamespace(frame_id="cam"))


def test_camera_info_undistorts_or_refuses():
    assert camera_of(_info("plumb_bob", [0] * 5)).maps is None
    cam = camera_of(_info("plumb_bob", [-0.2, 0.05, 0, 0, 0]))
    img = np.random.default_rng(2).integers(0, 256, (240, 320, 3), dtype=np.uint8)
    k = np.array([[300, 0, 160], [0, 300, 120], [0, 0, 1.0]])
    want = cv2.undistort(img, k, np.array([-0.2, 0.05, 0, 0, 0]))
    assert np.abs(cam.undistort(img).astype(int) - want).mean() < 1.0
    with pytest.raises(ImageFault, match="'kannala'"):
        camera_of(_info("kannala", [0.1, 0, 0, 0]))
    with pytest.raises(ImageFault, match="pinhole"):
        camera_of(_info("plumb_bob", [0] * 5, K=(0.0, 300.0, 160.0, 120.0)))


def test_register_depth_moves_the_surface_with_the_camera():
    K = Intrinsics(100.0, 100.0, 49.5, 49.5, 100, 100)
    wall = np.full((100, 100), 4.0, np.float32)
    assert np.allclose(register_depth(wall, K, K, np.eye(4))[5:-5, 5:-5], 4.0)
    T = np.eye(4)
    T[:3, 3] = (0.0, 0.0, -1.0)  # the colour camera 1 m in front of the depth camera
    got = register_depth(wall, K, K, T)
    assert np.allclose(got[got > 0], 3.0) and (got > 0).mean() > 0.5


def test_presets_match_by_topic_ending():
    topics = {"/zed2i/zed_node/rgb/image_rect_color/compressed": "sensor_msgs/msg/CompressedImage",
              "/zed2i/zed_node/rgb/image_rect_color": "sensor_msgs/msg/Image",
              "/zed2i/zed_node/depth/depth_registered": "sensor_msgs/msg/Image",
              "/zed2i/zed_node/rgb/camera_info": "sensor_msgs/msg/CameraInfo",
              "/zed2i/zed_node/odom": "nav_msgs/msg/Odometry", "/camera/depth/image": "sensor_msgs/msg/Image"}
    got = select_topics(topics, Camera.ZED)
    assert got["colour"].endswith("image_rect_color/compressed") and got["depth"].endswith("depth_registered")
    assert got["odom"] == "/zed2i/zed_node/odom"
    over = select_topics(topics, Camera.ZED, colour="/zed2i/zed_node/rgb/image_rect_color")
    assert over["colour"] == "/zed2i/zed_node/rgb/image_rect_color"
    generic = select_topics({"/camera/depth/image": "sensor_msgs/msg/Image"}, Camera.GENERIC)
    assert generic["colour"] is None and generic["depth"] == "/camera/depth/image"  # a depth image is never colour


def test_depth_through_image_transports_compressed_plugin():
    """A 16UC1 topic through image_transport's ``compressed`` plugin: a plain 16-bit PNG, exact millimetres."""
    mm = np.array([[0, 1234], [65535, 7]], np.uint16)
    png = np.frombuffer(cv2.imencode(".png", mm)[1].tobytes(), np.uint8)
    want = np.multiply(mm, np.float32(1e-3), dtype=np.float32)
    assert np.array_equal(depth_of(SimpleNamespace(format="16UC1; png compressed", data=png)), want)
    with pytest.raises(ImageFault, match="cannot hold depth"):
        depth_of(SimpleNamespace(format="16UC1; jpeg compressed", data=png))
    grey = np.frombuffer(cv2.imencode(".png", mm.astype(np.uint8))[1].tobytes(), np.uint8)
    with pytest.raises(ImageFault, match="16-bit"):
        depth_of(SimpleNamespace(format="16UC1; png compressed", data=grey))


def test_topics_chosen_by_what_they_hold():
    """A depth camera's 16UC1 image under a name no preset knows is depth; an rgb8 camera is colour before a
    grey fisheye that sorts first; a depth image is never colour, whatever its name."""
    from parkingtwin.bags.topics import ImageKind

    img, jpg = "sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"
    topics = {"/spot/camera/fisheye/image_raw": img, "/spot/camera/rgb/image_raw": img,
              "/spot/depth/frontleft/image": img, "/spot/camera_info": "sensor_msgs/msg/CameraInfo"}
    kinds = {"/spot/camera/fisheye/image_raw": ImageKind.MONO, "/spot/camera/rgb/image_raw": ImageKind.COLOUR,
             "/spot/depth/frontleft/image": ImageKind.DEPTH}
    assert select_topics(topics, Camera.GENERIC)["colour"] == "/spot/camera/fisheye/image_raw"  # names alone
    got = select_topics(topics, Camera.GENERIC, kinds=kinds)
    assert got["colour"] == "/spot/camera/rgb/image_raw" and got["depth"] == "/spot/depth/frontleft/image"
    grey = {"/a/image_raw": img, "/b/image_raw/compressed": jpg}
    only = select_topics(grey, Camera.GENERIC, kinds={"/a/image_raw": ImageKind.MONO,
                                                      "/b/image_raw/compressed": ImageKind.DEPTH})
    assert only["colour"] == "/a/image_raw" and only["depth"] == "/b/image_raw/compressed"


@pytest.mark.parametrize("fmt, kind", [("rgb8; jpeg compressed bgr8", "colour"), ("jpeg", "colour"),
                                       ("mono8; jpeg compressed mono8", "mono"), ("16UC1; png compressed", "depth"),
                                       ("32FC1; compressedDepth png", "depth")])
def test_image_kind_of_compressed_formats(fmt, kind):
    from parkingtwin.bags.topics import image_kind

    assert image_kind(SimpleNamespace(format=fmt)).value == kind

"""An ICPARK-layout sequence written as a ROS recording, the way a ZED or RealSense robot records one: colour (raw or
compressed), depth (32FC1 metres, 16UC1 millimetres, or image_transport's compressedDepth), CameraInfo, the
robot's odometry and /tf (``odom -> base_link``, moving) and /tf_static (``base_link -> camera optical frame``).
The colour is the sequence's as recorded: a sim folder's ``exposure.txt`` and ``vignette.png`` are not applied (no
driver applies them). The exposure goes where a driver puts it: the RealSense layout writes each colour frame's
``actual_exposure`` (10 ms at the sequence's reference, times 2^EV) on ``.../color/metadata`` as realsense2_camera
does; ZED's wrapper publishes no per-frame exposure (a reader estimates it, :mod:`parkingtwin.selfcal`).

The odom frame starts at the robot's first pose, as a robot's odometry does: the world (map) pose of the recording
is ``world_from_odom`` (returned, and written beside the bag as ``world_from_odom.txt``).
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from parkingtwin.datasets import IcparkDataset
from parkingtwin.errors import InputError
from parkingtwin.photometric import read_photometric

from .exposure import METADATA_DEFINITION, METADATA_TYPE
from .topics import Camera

__all__ = ["BASE_FROM_OPTICAL", "LAYOUTS", "BagEncoding", "BagLayout", "RosMessages", "write_bag"]

# base_link (x forward, y left, z up) from the camera's optical frame (x right, y down, z forward), 1.2 m up
BASE_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0, 0.10], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 1.20], [0, 0, 0, 1.0]])
FRAME_NS = 33_333_333
T0_NS = 1_760_000_000 * 1_000_000_000


@dataclass(frozen=True)
class BagLayout:
    colour: str
    depth: str
    info: str
    optical_frame: str
    odom: str | None
    metadata: str | None = None  # the colour stream's metadata (exposure and gain), where the driver publishes it


LAYOUTS = {
    Camera.ZED: BagLayout("/zed/zed_node/rgb/image_rect_color", "/zed/zed_node/depth/depth_registered",
                          "/zed/zed_node/rgb/camera_info", "zed_left_camera_frame_optical", "/zed/zed_node/odom"),
    Camera.REALSENSE: BagLayout("/camera/camera/color/image_raw", "/camera/camera/aligned_depth_to_color/image_raw",
                                "/camera/camera/color/camera_info", "camera_color_optical_frame", None,
                                "/camera/camera/color/metadata"),
    Camera.GENERIC: BagLayout("/camera/image_raw", "/camera/depth/image_raw", "/camera/camera_info",
                              "camera_optical_frame", "/odom"),
}


class RosMessages:
    """Message builders for one typestore (ROS 2 Humble, or ROS 1 Noetic: a header ``seq``, CameraInfo ``K``/``D``)."""

    def __init__(self, ros1: bool) -> None:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        self.ros1 = ros1
        self.ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        if ros1:  # Noetic's store lacks tf2_msgs; its definition is one line
            self.ts.register(
                get_types_from_msg("geometry_msgs/TransformStamped[] transforms", "tf2_msgs/msg/TFMessage")
            )
        self.ts.register(get_types_from_msg(METADATA_DEFINITION, METADATA_TYPE))  # RealSense's, not in the stores
        self.T = self.ts.types

    def serialize(self, msg, msgtype: str) -> bytes:
        return bytes(self.ts.serialize_ros1(msg, msgtype) if self.ros1 else self.ts.serialize_cdr(msg, msgtype))

    def header(self, ns: int, frame: str):
        stamp = self.T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        kw = {"seq": 0} if self.ros1 else {}
        return self.T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame, **kw)

    def image(self, ns: int, frame: str, arr: np.ndarray, encoding: str):
        h, w = arr.shape[:2]
        data = np.ascontiguousarray(arr).view(np.uint8).reshape(-1)
        return self.T["sensor_msgs/msg/Image"](header=self.header(ns, frame), height=h, width=w, encoding=encoding,
                                                is_bigendian=0, step=data.size // h, data=data)

    def compressed(self, ns: int, frame: str, fmt: str, data: bytes):
        return self.T["sensor_msgs/msg/CompressedImage"](header=self.header(ns, frame), format=fmt,
                                                          data=np.frombuffer(data, np.uint8))

    def metadata(self, ns: int, frame: str, exposure: float, gain: float):
        """realsense2_camera's Metadata of a colour frame: its ``actual_exposure`` and ``gain_level``."""
        data = json.dumps({"frame_number": int((ns - T0_NS) // FRAME_NS), "actual_exposure": round(exposure, 3),
                           "gain_level": gain, "auto_exposure": 1})
        return self.T[METADATA_TYPE](header=self.header(ns, frame), json_data=data)

    def info(self, ns: int, frame: str, K) -> object:
        k = np.array([K.fx, 0, K.cx, 0, K.fy, K.cy, 0, 0, 1], float)
        p = np.array([K.fx, 0, K.cx, 0, 0, K.fy, K.cy, 0, 0, 0, 1, 0], float)
        roi = self.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
        mats = {"D": np.zeros(5), "K": k, "R": np.eye(3).reshape(-1), "P": p}
        if not self.ros1:
            mats = {key.lower(): v for key, v in mats.items()}
        return self.T["sensor_msgs/msg/CameraInfo"](header=self.header(ns, frame), height=K.height, width=K.width,
                                                     distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi,
                                                     **mats)

    def transform(self, ns: int, parent: str, child: str, T: np.ndarray):
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        g = self.T
        tr = g["geometry_msgs/msg/Transform"](
            translation=g["geometry_msgs/msg/Vector3"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
            rotation=g["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        )
        stamped = g["geometry_msgs/msg/TransformStamped"](header=self.header(ns, parent), child_frame_id=child,
                                                          transform=tr)
        return g["tf2_msgs/msg/TFMessage"](transforms=[stamped])

    def odometry(self, ns: int, parent: str, child: str, T: np.ndarray):
        g = self.T
        q = Rotation.from_matrix(T[:3, :3]).as_quat()
        pose = g["geometry_msgs/msg/Pose"](
            position=g["geometry_msgs/msg/Point"](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
            orientation=g["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        )
        cov = np.zeros(36)
        zero = g["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
        twist = g["geometry_msgs/msg/Twist"](linear=zero, angular=zero)
        return g["nav_msgs/msg/Odometry"](header=self.header(ns, parent), child_frame_id=child,
                                          pose=g["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
                                          twist=g["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov))


def _compressed_depth(depth: np.ndarray, fmt: str) -> bytes:
    """image_transport's compressedDepth: header (format 0 = INV_DEPTH, quantisation A, B) + 16-bit PNG."""
    if fmt == "32FC1":
        qa, qb = 100.0 * (10.0 + 1.0), 1.0 - 100.0  # the plugin's defaults: depth_quantization 100, depth_max 10 m
        inv = np.where(depth > 0, qa / np.maximum(depth, 1e-6) + qb, 0)
        png = np.clip(np.rint(inv), 0, 65535).astype(np.uint16)
    else:
        qa = qb = 0.0
        png = np.clip(np.rint(depth * 1000.0), 0, 65535).astype(np.uint16)
    _, buf = cv2.imencode(".png", png)
    return struct.pack("<iff", 0, qa, qb) + buf.tobytes()


def _open_writer(out: Path, storage: str):
    if storage == "ros1":
        from rosbags.rosbag1 import Writer

        return Writer(out if out.suffix == ".bag" else out.with_suffix(".bag"))
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    return Writer(out, version=8, storage_plugin=plugin)


def _colour_message(m: RosMessages, ns: int, frame: str, rgb: np.ndarray, codec: str, camera: Camera):
    """The colour as the camera's driver sends it: compressed (``jpeg`` quality 95, ``png``) or raw (``raw``: the
    ZED's bgra8, RealSense's rgb8, else bgr8)."""
    if codec in ("jpeg", "png"):
        params = [cv2.IMWRITE_JPEG_QUALITY, 95] if codec == "jpeg" else []
        _, buf = cv2.imencode("." + ("jpg" if codec == "jpeg" else "png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params)
        return "sensor_msgs/msg/CompressedImage", m.compressed(
            ns, frame, f"rgb8; {codec} compressed bgr8", buf.tobytes()
        )
    enc = {Camera.ZED: "bgra8", Camera.REALSENSE: "rgb8"}.get(camera, "bgr8")
    conv = {"bgra8": cv2.COLOR_RGB2BGRA, "bgr8": cv2.COLOR_RGB2BGR}.get(enc)
    return "sensor_msgs/msg/Image", m.image(ns, frame, cv2.cvtColor(rgb, conv) if conv is not None else rgb, enc)


def _depth_message(m: RosMessages, ns: int, frame: str, depth: np.ndarray, codec: str):
    """Depth as ``32FC1`` metres, ``16UC1`` millimetres, or ``compressedDepth`` (32FC1 inverse depth, PNG)."""
    if codec == "compressedDepth":
        return "sensor_msgs/msg/CompressedImage", m.compressed(ns, frame, "32FC1; compressedDepth png",
                                                               _compressed_depth(depth, "32FC1"))
    if codec == "16UC1":
        return "sensor_msgs/msg/Image", m.image(ns, frame, np.clip(np.rint(depth * 1000), 0, 65535).astype(np.uint16),
                                                "16UC1")
    return "sensor_msgs/msg/Image", m.image(ns, frame, depth.astype(np.float32), "32FC1")


@dataclass(frozen=True)
class BagEncoding:
    """How a recording is written: the ``camera``'s topics, the ``storage`` (mcap, sqlite3 or ros1), the ``colour``
    and ``depth`` encodings, depth stamped ``depth_skew_ms`` after the colour, and the driver's ``exposure`` metadata
    (false: a recording made without it)."""

    camera: Camera = Camera.ZED
    storage: str = "mcap"
    colour: str = "jpeg"
    depth: str = "32FC1"
    depth_skew_ms: float = 0.0
    exposure: bool = True


def write_bag(dataset: str | Path, out: str | Path, encoding: BagEncoding = BagEncoding(),
              frames: int | None = None, progress: bool = False) -> dict:
    """Write ``frames`` (default all) of an ICPARK-layout sequence as a recording at ``out``, as ``encoding`` says.
    Frames are 30 frames/s apart. Returns the topics, ``world_from_odom`` (4, 4 as a list) and the bytes written."""
    e = encoding
    camera, storage, colour, depth, exposure = e.camera, e.storage, e.colour, e.depth, e.exposure
    ds = IcparkDataset(dataset, photometric=False)  # the colour as the sensor gave it: no camera undoes its exposure
    cal = read_photometric(dataset, ds.names, (ds.K.height, ds.K.width)) if exposure else None
    exposure = cal.exposure if cal is not None else {}
    n = min(len(ds), frames) if frames else len(ds)
    out, lay, m = Path(out), LAYOUTS[Camera(camera)], RosMessages(storage == "ros1")
    if out.exists():
        raise InputError(out, "exists already", "give a new path for the recording")
    base = [ds.pose(i) @ np.linalg.inv(BASE_FROM_OPTICAL) for i in range(n)]
    world_from_odom = base[0]
    writer = _open_writer(out, storage)
    topics = {"colour": lay.colour + ("/compressed" if colour in ("jpeg", "png") else ""),
              "depth": lay.depth + ("/compressedDepth" if depth == "compressedDepth" else ""),
              "info": lay.info, "odom": lay.odom}
    ctype = "sensor_msgs/msg/CompressedImage" if colour in ("jpeg", "png") else "sensor_msgs/msg/Image"
    dtype = "sensor_msgs/msg/CompressedImage" if depth == "compressedDepth" else "sensor_msgs/msg/Image"
    with writer:
        conn = {"colour": writer.add_connection(topics["colour"], ctype, typestore=m.ts),
                "depth": writer.add_connection(topics["depth"], dtype, typestore=m.ts),
                "info": writer.add_connection(lay.info, "sensor_msgs/msg/CameraInfo", typestore=m.ts),
                "tf": writer.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=m.ts),
                "tf_static": writer.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=m.ts)}
        if lay.odom:
            conn["odom"] = writer.add_connection(lay.odom, "nav_msgs/msg/Odometry", typestore=m.ts)
        if lay.metadata and exposure:
            conn["metadata"] = writer.add_connection(lay.metadata, METADATA_TYPE, typestore=m.ts)
            topics["metadata"] = lay.metadata
        writer.write(conn["tf_static"], T0_NS, m.serialize(m.transform(T0_NS, "base_link", lay.optical_frame,
                                                                       BASE_FROM_OPTICAL), "tf2_msgs/msg/TFMessage"))
        skew = round(e.depth_skew_ms * 1e6)
        for i in tqdm(range(n), desc="bag", unit="frame", disable=not progress):
            ns = T0_NS + i * FRAME_NS
            odom = np.linalg.inv(world_from_odom) @ base[i]
            f = ds.frame(i)
            parts = [(ns, "tf", "tf2_msgs/msg/TFMessage", m.transform(ns, "odom", "base_link", odom)),
                     (ns, "info", "sensor_msgs/msg/CameraInfo", m.info(ns, lay.optical_frame, ds.K)),
                     (ns, "colour", *_colour_message(m, ns, lay.optical_frame, f.rgb, colour, Camera(camera))),
                     (ns + skew, "depth", *_depth_message(m, ns + skew, lay.optical_frame, f.depth, depth))]
            if lay.odom:
                parts.append((ns, "odom", "nav_msgs/msg/Odometry", m.odometry(ns, "odom", "base_link", odom)))
            if "metadata" in conn and ds.names[i] in exposure:
                us = 10_000.0 * 2.0 ** exposure[ds.names[i]]
                parts.append((ns, "metadata", METADATA_TYPE, m.metadata(ns, lay.optical_frame, us, 16.0)))
            for t, role, msgtype, msg in sorted(parts, key=lambda p: p[0]):
                writer.write(conn[role], t, m.serialize(msg, msgtype))
    where = out if out.exists() else out.with_suffix(".bag")
    (where.parent / f"{where.name}.world_from_odom.txt").write_text(
        "\n".join(" ".join(f"{v:.17g}" for v in row) for row in world_from_odom) + "\n")
    size = sum(p.stat().st_size for p in where.rglob("*") if p.is_file()) if where.is_dir() else where.stat().st_size
    return {"bag": str(where), "frames": n, "camera": Camera(camera).value, "storage": storage, "topics": topics,
            "world_from_odom": world_from_odom.tolist(), "bytes": size}

"""A robot's own ROS 2 topics, carried by zenoh, as ParkingTwin frames (``parkingtwin ros-robot``).

ROS 2 puts its topics on zenoh two ways, and both carry the CDR payload as ROS serialises it:

- rmw_zenoh (ROS 2's zenoh middleware): ``<domain>/<topic>/<package>::msg::dds_::<Type>_/<RIHS01 hash>``;
- zenoh-bridge-ros2dds (DDS topics bridged): ``<topic>`` (the topic name without its leading slash).

This bridge runs beside the robot: it subscribes to the camera's topics, /tf and /tf_static (and odometry), pairs
colour with depth by stamp, poses each pair from tf at its stamp, and publishes ``parkingtwin.frame/1`` on the
robot's own frame key. The worker is left as it is: it speaks one message format, robots authenticate as themselves
(per-robot ACL), and no CDR parser faces the network inside the process that holds the store.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
import zenoh

from parkingtwin.bags.dataset import BagOptions, add_transforms, read_errors, stamp_ns
from parkingtwin.bags.images import (
    CameraModel,
    ImageFault,
    camera_of,
    colour_of,
    depth_of,
)
from parkingtwin.bags.tf import TransformBuffer, TransformMissing
from parkingtwin.bags.topics import PRESETS, Camera
from parkingtwin.datasets import check_pose
from parkingtwin.params import ServiceParams

from .acks import AckPolicy, Keeper
from .keys import Keys
from .messages import FrameHeader, encode_frame

__all__ = ["KeyStyle", "LivePairer", "RosBridge", "RosNaming", "live_topics", "ros_key", "type_from_key"]

_TYPES = {"colour": None, "depth": None, "info": "sensor_msgs/msg/CameraInfo", "odom": "nav_msgs/msg/Odometry",
          "tf": "tf2_msgs/msg/TFMessage", "tf_static": "tf2_msgs/msg/TFMessage"}
_NAMESPACE = {Camera.ZED: "/zed/zed_node", Camera.REALSENSE: "/camera/camera", Camera.GENERIC: "/camera"}


class KeyStyle(str, Enum):
    RMW_ZENOH = "rmw_zenoh"
    BRIDGE = "bridge"


@dataclass(frozen=True)
class RosNaming:
    """Where a robot's ROS 2 topics are on zenoh: the key ``style`` (rmw_zenoh's or zenoh-bridge-ros2dds'), the ROS
    ``domain`` id and the robot's topic ``namespace`` (None: the camera preset's)."""

    style: KeyStyle = KeyStyle.RMW_ZENOH
    domain: int = 0
    namespace: str | None = None


def ros_key(style: KeyStyle, topic: str, msgtype: str | None = None, domain: int = 0, type_hash: str = "*") -> str:
    """The zenoh key of a ROS 2 topic (``msgtype`` None: any type, for subscribing)."""
    name = topic.strip("/")
    if KeyStyle(style) is KeyStyle.BRIDGE:
        return name
    dds = "*" if msgtype is None else "{}::{}::dds_::{}_".format(*msgtype.split("/"))
    return f"{domain}/{name}/{dds}/{type_hash}"


def type_from_key(key: str) -> str | None:
    """``sensor_msgs/msg/Image`` from an rmw_zenoh key (None when the key does not carry one)."""
    parts = key.split("/")
    if len(parts) < 4 or "::dds_::" not in parts[-2]:
        return None
    pkg, kind, _, name = parts[-2].split("::")
    return f"{pkg}/{kind}/{name.rstrip('_')}"


def _image_type(topic: str) -> str:
    return "sensor_msgs/msg/CompressedImage" if topic.endswith(("/compressed", "/compressedDepth")) else \
        "sensor_msgs/msg/Image"


def live_topics(options: BagOptions, namespace: str | None = None) -> dict[str, list[str]]:
    """Role -> the topics to subscribe to for it: the overrides, else the preset's names under ``namespace``
    (default: the driver's own, e.g. ``/zed/zed_node``); every alternative of the preset is subscribed, the first
    to deliver is used."""
    cam = Camera(options.camera)
    p, ns = PRESETS[cam], (namespace if namespace is not None else _NAMESPACE[cam]).rstrip("/")
    def under(names: list[str]) -> list[str]:
        return [f"{ns}/{n}" for n in names]

    odom = [options.odom_topic] if options.odom_topic else (under(p.odom) if cam is Camera.ZED else
                                                            ["/odom"] if p.odom else [])
    return {"colour": [options.colour_topic] if options.colour_topic else under(p.colour),
            "depth": [options.depth_topic] if options.depth_topic else under(p.depth),
            "info": [options.info_topic] if options.info_topic else under(p.info),
            "odom": odom, "tf": ["/tf"], "tf_static": ["/tf_static"]}


@dataclass
class _Pending:
    stamp: int
    frame: str
    msg: object
    arrived: float  # time.monotonic()


@dataclass
class LivePairer:
    """Colour and depth waiting for each other and for tf (bounded), released as posed pairs."""

    options: BagOptions
    keep: int = 30
    tf_wait_s: float = 1.0
    tf: TransformBuffer = field(default_factory=TransformBuffer)
    camera: CameraModel | None = None
    colour: deque = field(default_factory=deque)
    depth: deque = field(default_factory=deque)
    dropped: dict = field(default_factory=dict)
    world: np.ndarray | None = None

    def __post_init__(self) -> None:
        o = self.options
        if o.world_from_odom is not None:
            self.world = check_pose(np.reshape(o.world_from_odom, (4, 4)), "--world-from-odom")

    def drop(self, why: str, n: int = 1) -> None:
        self.dropped[why] = self.dropped.get(why, 0) + n

    def add_image(self, role: str, stamp: int, frame: str, msg) -> None:
        q = self.colour if role == "colour" else self.depth
        if role == "colour" and q and stamp <= q[-1].stamp:
            self.drop("colour stamp not after the previous one")
            return
        q.append(_Pending(stamp, frame.lstrip("/"), msg, time.monotonic()))
        while len(q) > self.keep:
            q.popleft()
            self.drop(f"{role} not paired in time")

    def _fixed(self, cam: str) -> str:
        if self.options.fixed_frame:
            return self.options.fixed_frame.lstrip("/")
        frames = self.tf.frames()
        return next((f for f in ("map", "odom") if f in frames), self.tf.root(cam))

    def _depth_for(self, c: _Pending) -> _Pending | None:
        tol = self.options.tolerance_ms * 1e6
        near = [d for d in self.depth if abs(d.stamp - c.stamp) <= tol]
        return min(near, key=lambda d: abs(d.stamp - c.stamp)) if near else None

    def ready(self) -> list[tuple[int, object, object, np.ndarray]]:
        """(stamp, colour msg, depth msg, T_wc (4, 4)) of the pairs that can go, oldest first."""
        out, now = [], time.monotonic()
        while self.colour:
            c = self.colour[0]
            d = self._depth_for(c)
            late = now - c.arrived > self.tf_wait_s
            if d is None:
                if late or any(x.stamp > c.stamp + self.options.tolerance_ms * 1e6 for x in self.depth):
                    self.colour.popleft()
                    self.drop("no depth within tolerance")
                    continue
                break
            T = self._pose(c)
            if T is None:
                if late:
                    self.colour.popleft()
                    self.drop("no transform at the image's stamp")
                    continue
                break
            self.colour.popleft()
            while self.depth and self.depth[0].stamp <= d.stamp:  # used, or too old to pair with a later colour
                if self.depth.popleft() is not d:
                    self.drop("depth without a colour image")
            out.append((c.stamp, c.msg, d.msg, T))
        if self.colour:
            self.tf.prune(self.colour[0].stamp - 10**10)
        return out

    def _pose(self, c: _Pending) -> np.ndarray | None:
        if self.camera is None:
            return None
        fixed = self._fixed(c.frame)
        try:
            T, ok = self.tf.lookup(fixed, c.frame, [c.stamp])
        except TransformMissing:
            return None
        if not ok[0]:
            return None
        if self.world is None:  # --first-pose: the first frame fixes where the odom frame lies in the world
            first = self.options.first_pose_world
            self.world = (check_pose(np.reshape(first, (4, 4)), "--first-pose") @ np.linalg.inv(T[0])
                          if first is not None else np.eye(4))
        return self.world @ T[0]


class RosBridge:
    """Subscribes to one robot's ROS 2 topics on ``session`` and publishes its frames on ``keys.frames(robot)``.

    ``counts``: messages received per role; ``rejects``: messages that do not parse or decode (counted, the bridge
    goes on); the pairer's ``dropped``: images that never found their partner or their pose; ``sent``: frames out,
    each kept until the workers' commits hold it and sent again while they do not (``acks``: service/acks.py).
    A frame's seq counts on from the bridge's start in milliseconds times a million, so that a bridge started again
    sends seqs no earlier run sent (a worker takes a seq it holds for a frame sent again).
    """

    def __init__(self, session: zenoh.Session, keys: Keys, robot: str, options: BagOptions,
                 naming: RosNaming = RosNaming(), colour_codec: str = "jpeg",
                 limits: ServiceParams = ServiceParams(), acks: AckPolicy = AckPolicy()) -> None:
        from rosbags.typesys import Stores, get_typestore

        domain, namespace = naming.domain, naming.namespace
        self.session, self.keys, self.robot, self.style = session, keys, robot, KeyStyle(naming.style)
        # what a worker takes (its defaults): a larger camera or message is refused here, counted, not sent to vanish
        self.max_pixels, self.max_bytes = limits.max_pixels, limits.max_message_bytes
        self.camera_changes = 0
        self._info: tuple | None = None  # the CameraInfo the camera was made of
        self.codec, self.ts = colour_codec, get_typestore(Stores.ROS2_HUMBLE)
        self.pairer = LivePairer(options)
        self.topics = live_topics(options, namespace)
        self.counts: dict[str, int] = {}
        self.rejects: dict[str, int] = {}
        self.sent = 0
        self.first_seq = int(time.time() * 1000) * 1_000_000
        self.last_colour: float | None = None  # monotonic s of the last colour image (None: none yet)
        self._lock, self._wake = threading.Lock(), threading.Event()
        self._subs = [session.declare_subscriber(ros_key(self.style, t, domain=domain), self._handler(role, t))
                      for role, names in self.topics.items() for t in names]
        self.pub = session.declare_publisher(keys.frames(robot), congestion_control=zenoh.CongestionControl.BLOCK,
                                             priority=zenoh.Priority.DATA)
        self.keeper = Keeper(session, keys, robot, self.pub, acks).start()
        for role, t in (("tf_static", "/tf_static"),):  # a latched topic: ask the publication caches for it
            for reply in session.get(ros_key(self.style, t, domain=domain), timeout=1.0):
                if reply.ok is not None:
                    self._on(role, t, reply.ok)

    def _handler(self, role: str, topic: str):
        return lambda sample: self._on(role, topic, sample)

    def _on(self, role: str, topic: str, sample: zenoh.Sample) -> None:
        """One message from zenoh: parsed (CDR), taken into the pairer; a bad one is counted and dropped."""
        msgtype = _TYPES[role] or type_from_key(str(sample.key_expr)) or _image_type(topic)
        try:
            msg = self.ts.deserialize_cdr(sample.payload.to_bytes(), msgtype)
            with self._lock:
                self.counts[role] = self.counts.get(role, 0) + 1
                self._take(role, msg, topic)
        except (*read_errors(), ImageFault, ValueError, AttributeError, KeyError) as exc:
            with self._lock:
                why = f"{role}: {exc.__class__.__name__}"
                self.rejects[why] = self.rejects.get(why, 0) + 1
        self._wake.set()

    def _take(self, role: str, msg, topic: str) -> None:
        p = self.pairer
        if role in ("colour", "depth"):
            chosen = self.topics[role]
            if len(chosen) > 1:  # the first alternative to deliver is the robot's: the others are ignored after
                self.topics[role] = [topic]
            elif chosen[0] != topic:
                return
            p.add_image(role, stamp_ns(msg.header), msg.header.frame_id, msg)
            if role == "colour":
                self.last_colour = time.monotonic()
        elif role == "info":
            self._camera_info(msg)
        elif role in ("tf", "tf_static", "odom"):
            add_transforms(p.tf, role, msg, topic)

    def _camera_info(self, msg) -> None:
        """The camera from a CameraInfo the first time, and again whenever it changes (a new resolution or
        calibration mid-stream); one over the worker's pixel limit raises ImageFault (counted) and changes nothing."""
        k, d = (msg.k, msg.d) if hasattr(msg, "k") else (msg.K, msg.D)
        info = (tuple(np.asarray(k, float).ravel()), tuple(np.asarray(d, float).ravel()), int(msg.width),
                int(msg.height), str(msg.distortion_model))
        if info == self._info:
            return
        camera = camera_of(msg, self.max_pixels)
        self.camera_changes += self._info is not None
        self.pairer.camera, self._info = camera, info

    def step(self, timeout_s: float = 0.2) -> int:
        """Publish every pair that is ready; returns how many went."""
        self._wake.wait(timeout_s)
        self._wake.clear()
        with self._lock:
            pairs = self.pairer.ready()
            camera = self.pairer.camera
        for stamp, cmsg, dmsg, T in pairs:
            try:
                rgb = camera.undistort(colour_of(cmsg))
                depth = camera.undistort(depth_of(dmsg), depth=True)
                if rgb.shape[:2] != (camera.K.height, camera.K.width) or depth.shape != rgb.shape[:2]:
                    raise ImageFault("image size differs from the CameraInfo's")
            except (ImageFault, ValueError) as exc:
                why = f"decode: {exc.__class__.__name__}"
                self.rejects[why] = self.rejects.get(why, 0) + 1
                continue
            mm = np.clip(np.rint(depth * 1000.0), 0, 65535).astype(np.uint16)
            seq = self.first_seq + self.sent
            header = FrameHeader(self.keys.site, self.keys.floor, self.robot, seq, stamp_ns=stamp)
            msg = encode_frame(header, T, camera.K, rgb, mm, 1000.0, colour_codec=self.codec)
            if len(msg) > self.max_bytes:  # a worker would refuse it, or zenoh drop it unseen: counted here
                self.rejects["oversize"] = self.rejects.get("oversize", 0) + 1
                continue
            self.pub.put(msg)
            self.keeper.sent(seq, msg)
            self.sent += 1
        return len(pairs)

    def finish(self) -> dict:
        """Wait for the workers' commits to hold the last frames (at most the policy's ``wait_s``); what became of
        the frames sent (service/acks.py)."""
        return self.keeper.finish()

    def status(self) -> dict:
        with self._lock:
            return {"robot": self.robot, "keys": self.style.value, "received": dict(self.counts), "sent": self.sent,
                    "camera_changes": self.camera_changes,
                    "dropped": dict(self.pairer.dropped), "rejects": dict(self.rejects),
                    "topics": {k: v for k, v in self.topics.items()}}

    def close(self) -> None:
        self.keeper.stop()
        for s in self._subs:
            s.undeclare()
        self.pub.undeclare()

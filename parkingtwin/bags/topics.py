"""Which topics of a recording are the camera: presets for the cameras parking-lot robots carry, each topic
overridable, matched by the end of the topic name (a driver's namespace, ``/zed/zed_node`` or ``/camera/camera``,
varies from robot to robot)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import Enum

__all__ = ["IMAGE_TYPES", "PRESETS", "Camera", "CameraTopics", "select_topics"]

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
ODOM_TYPE = "nav_msgs/msg/Odometry"
TF_TYPE = "tf2_msgs/msg/TFMessage"
METADATA_TYPE = "realsense2_camera_msgs/msg/Metadata"  # the frame's exposure and gain (parkingtwin.bags.exposure)


class Camera(str, Enum):
    ZED = "zed"
    REALSENSE = "realsense"
    GENERIC = "generic"


@dataclass(frozen=True)
class CameraTopics:
    """Topic names or endings, in order of preference; ``odom`` empty: poses from /tf only."""

    colour: tuple[str, ...]
    depth: tuple[str, ...]
    info: tuple[str, ...]
    odom: tuple[str, ...] = ()
    depth_info: tuple[str, ...] = ()
    metadata: tuple[str, ...] = ()  # the colour stream's per-frame metadata, where the driver publishes it


PRESETS = {
    # zed_wrapper (ROS 2): rectified colour (raw bgra8 or compressed), depth registered to the left camera (32FC1)
    Camera.ZED: CameraTopics(
        colour=(
            "rgb/image_rect_color/compressed",
            "rgb/image_rect_color",
            "left/image_rect_color/compressed",
            "left/image_rect_color",
        ),
        depth=("depth/depth_registered", "depth/depth_registered/compressedDepth"),
        info=("rgb/camera_info", "left/camera_info"),
        odom=("odom",),
        depth_info=("depth/camera_info",),
    ),
    # realsense2_camera: colour and the depth aligned to it (16UC1 mm); poses from /tf
    Camera.REALSENSE: CameraTopics(
        colour=("color/image_raw/compressed", "color/image_raw"),
        depth=("aligned_depth_to_color/image_raw", "aligned_depth_to_color/image_raw/compressedDepth"),
        info=("color/camera_info",),
        depth_info=("aligned_depth_to_color/camera_info",),
        metadata=("color/metadata",),
    ),
    # anything else: the image topics by their names
    Camera.GENERIC: CameraTopics(
        colour=(
            "image_rect_color/compressed",
            "image_rect_color",
            "image_raw/compressed",
            "image_raw",
            "image/compressed",
            "image",
        ),
        depth=(
            "depth_registered",
            "depth/image_rect_raw",
            "depth/image_raw",
            "depth/image",
            "depth",
            "depth_registered/compressedDepth",
            "depth/image_raw/compressedDepth",
        ),
        info=("camera_info",),
        odom=("odom",),
    ),
}


def _match(wanted: tuple[str, ...], topics: dict[str, str], types: tuple[str, ...], exclude: str = "",
           no_depth: bool = False) -> str | None:
    """The first topic, by ``wanted``'s order, that is named so or ends in ``/`` + it, of one of ``types`` (with
    ``no_depth``: not a topic with "depth" in its name; a colour preset's ``image`` must not take a depth image)."""
    for w in wanted:
        if w.startswith("/"):
            if topics.get(w) in types:
                return w
            continue
        hits = sorted(t for t, ty in topics.items() if ty in types and t != exclude
                      and (t == "/" + w or t.endswith("/" + w)) and not (no_depth and "depth" in t.lower()))
        if hits:
            return hits[0]
    return None


def select_topics(topics: dict[str, str], camera: Camera = Camera.GENERIC, colour: str | None = None,
                  depth: str | None = None, info: str | None = None, odom: str | None = None) -> dict[str, str | None]:
    """The topics to read: ``{"colour", "depth", "info", "odom", "depth_info", "metadata"}`` (None: not in the
    recording) from
    ``topics`` (name -> message type), the preset and the overrides (a given name must be in the recording)."""
    p = PRESETS[Camera(camera)]
    p = replace(p, **{k: (v,) for k, v in (("colour", colour), ("depth", depth), ("info", info), ("odom", odom))
                      if v})
    got = {"colour": _match(p.colour, topics, IMAGE_TYPES, no_depth=colour is None)}
    got["depth"] = _match(p.depth, topics, IMAGE_TYPES, exclude=got["colour"] or "")
    got["info"] = _match(p.info, topics, (INFO_TYPE,))
    got["odom"] = _match(p.odom, topics, (ODOM_TYPE,)) if p.odom else None
    got["depth_info"] = _match(p.depth_info, topics, (INFO_TYPE,)) if p.depth_info else None
    got["metadata"] = _match(p.metadata, topics, (METADATA_TYPE,)) if p.metadata else None
    return got

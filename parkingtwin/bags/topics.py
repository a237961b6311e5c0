"""Which topics of a recording are the camera: presets for the cameras parking-lot robots carry, each topic
overridable, matched by the end of the topic name (a driver's namespace, ``/zed/zed_node`` or ``/camera/camera``,
varies from robot to robot) and by what the topic holds (its first message's encoding: a 16UC1 image is depth
whatever its name, a colour camera is taken before a grey one)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from enum import Enum

from .images import COLOUR_ENCODINGS, DEPTH_ENCODINGS

__all__ = ["IMAGE_TYPES", "PRESETS", "Camera", "CameraTopics", "ImageKind", "image_kind", "select_topics"]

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


class ImageKind(str, Enum):
    """What an image topic carries, from its first message's encoding or format."""

    COLOUR = "colour"
    MONO = "mono"  # a grey camera (mono8): colour only where no colour camera is recorded
    DEPTH = "depth"
    OTHER = "other"  # an encoding neither reader takes (bayer, yuv, 8-bit depth ...)


_DEPTH_ENCODINGS = tuple(e.lower() for e in DEPTH_ENCODINGS)  # (the reader's, in image_transport's lower case)
_COLOUR_ENCODINGS = tuple(e for e in COLOUR_ENCODINGS if e != "mono8")


def image_kind(msg) -> ImageKind:
    """The kind of an ``Image`` (its ``encoding``) or ``CompressedImage`` (its ``format``: image_transport writes
    ``"<encoding>; <codec> compressed ..."``, ``"<encoding>; compressedDepth ..."`` or just ``"jpeg"``)."""
    if hasattr(msg, "format"):
        fmt = msg.format.replace(" ", "").lower()
        enc = fmt.split(";")[0]
        if "compresseddepth" in fmt or enc in _DEPTH_ENCODINGS:
            return ImageKind.DEPTH
        return ImageKind.MONO if enc == "mono8" else ImageKind.COLOUR
    enc = msg.encoding.lower()
    if enc in _DEPTH_ENCODINGS:
        return ImageKind.DEPTH
    return ImageKind.COLOUR if enc in _COLOUR_ENCODINGS else ImageKind.MONO if enc == "mono8" else ImageKind.OTHER


def _named(t: str, w: str) -> bool:
    return t == w if w.startswith("/") else (t == "/" + w or t.endswith("/" + w))


def _match(wanted: tuple[str, ...], topics: dict[str, str], types: tuple[str, ...], exclude: str = "",
           ok=lambda t: True) -> str | None:
    """The first topic, by ``wanted``'s order, that is named so or ends in ``/`` + it, of one of ``types``, and
    that ``ok(topic)`` accepts."""
    for w in wanted:
        hits = sorted(t for t, ty in topics.items() if ty in types and t != exclude and _named(t, w) and ok(t))
        if hits:
            return hits[0]
    return None


def _image(wanted: tuple[str, ...], topics: dict[str, str], kinds: dict[str, ImageKind] | None, role: str,
           exclude: str, given: bool) -> str | None:
    """The colour or depth topic. With ``kinds`` (topic -> what its first message holds): only a topic of the
    role's kind (a colour camera before a grey one, whatever the names' order; a topic whose kind is not known is
    judged by its name), and where no name matches, a topic of that kind, a name with "depth" first for depth;
    without: by name alone (a colour preset's ``image``
    never takes a topic with "depth" in its name). A ``given`` name is taken as it is."""
    if given:
        return _match(wanted, topics, IMAGE_TYPES)
    if kinds is None:
        no_depth = (lambda t: "depth" not in t.lower()) if role == "colour" else (lambda t: True)
        return _match(wanted, topics, IMAGE_TYPES, exclude, no_depth)
    for kind in (ImageKind.COLOUR, ImageKind.MONO) if role == "colour" else (ImageKind.DEPTH,):
        got = _match(wanted, topics, IMAGE_TYPES, exclude, lambda t, k=kind: kinds.get(t, k) is k)
        if got is None:
            of_kind = sorted((role != "depth" or "depth" not in t.lower(), t) for t, k in kinds.items()
                             if k is kind and t != exclude)
            got = of_kind[0][1] if of_kind else None
        if got is not None:
            return got
    return None


def select_topics(topics: dict[str, str], camera: Camera = Camera.GENERIC, colour: str | None = None,
                  depth: str | None = None, info: str | None = None, odom: str | None = None,
                  kinds: dict[str, ImageKind] | None = None) -> dict[str, str | None]:
    """The topics to read: ``{"colour", "depth", "info", "odom", "depth_info", "metadata"}`` (None: not in the
    recording) from ``topics`` (name -> message type), the preset and the overrides (a given name must be in the
    recording); ``kinds``: what each image topic holds (:func:`image_kind` of its first message), so that topics
    are chosen by their content as well as their names."""
    p = PRESETS[Camera(camera)]
    p = replace(p, **{k: (v,) for k, v in (("colour", colour), ("depth", depth), ("info", info), ("odom", odom))
                      if v})
    got = {"colour": _image(p.colour, topics, kinds, "colour", "", colour is not None)}
    got["depth"] = _image(p.depth, topics, kinds, "depth", got["colour"] or "", depth is not None)
    got["info"] = _match(p.info, topics, (INFO_TYPE,))
    got["odom"] = _match(p.odom, topics, (ODOM_TYPE,)) if p.odom else None
    got["depth_info"] = _match(p.depth_info, topics, (INFO_TYPE,)) if p.depth_info else None
    got["metadata"] = _match(p.metadata, topics, (METADATA_TYPE,)) if p.metadata else None
    return got

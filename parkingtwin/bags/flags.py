"""The command-line flags that say how to read a recording (``reconstruct``, ``robot``, ``bag-info``)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TYPE_CHECKING

from parkingtwin.errors import InputError

from .topics import Camera

if TYPE_CHECKING:
    from .dataset import BagOptions

__all__ = ["add_bag_flags", "bag_options", "read_matrix"]


def add_bag_flags(p: argparse.ArgumentParser) -> None:
    """The flags that pick and pose a ROS recording's topics (reconstruct, robot, bag-info)."""
    g = p.add_argument_group("ROS recordings (rosbag2 MCAP/sqlite3, ROS 1 .bag)")
    g.add_argument("--camera", choices=[c.value for c in Camera], default=Camera.GENERIC.value,
                   help="topic preset: zed (zed_wrapper), realsense (realsense2_camera), generic (default)")
    g.add_argument("--colour-topic", help="colour image topic (Image or CompressedImage)")
    g.add_argument("--depth-topic", help="depth image topic (16UC1 mm, 32FC1 m, or compressedDepth)")
    g.add_argument("--info-topic", help="the colour camera's CameraInfo topic")
    g.add_argument(
        "--odom-topic", help="nav_msgs/Odometry topic for the robot's pose (default: the preset's, else /tf)"
    )
    g.add_argument("--fixed-frame", help="tf frame the poses are in (default: map, else odom, else the tree's root)")
    g.add_argument("--world-from-odom", metavar="FILE|16 NUMBERS",
                   help="4 x 4 pose of the fixed frame in the map's world (a text file, or 16 comma-separated numbers)")
    g.add_argument("--first-pose", metavar="FILE",
                   help="the first frame's 4 x 4 pose in the map's world (like ICPARK's first_pose_osm.txt)")
    g.add_argument("--pair-tolerance-ms", type=float, default=20.0,
                   help="colour and depth are one frame when their stamps differ by at most this (20 ms)")


def read_matrix(text: str, flag: str) -> tuple[float, ...]:
    """16 numbers, row-major, from a file or a comma/space-separated list; InputError naming ``flag`` otherwise."""
    import numpy as np

    path = Path(text)
    try:
        values = np.loadtxt(path).reshape(-1) if path.is_file() else \
            np.array([float(v) for v in text.replace(",", " ").split()])
    except (OSError, ValueError) as exc:
        raise InputError(flag, f"{text!r} is not a 4 x 4 matrix of numbers ({exc})") from None
    if values.size != 16 or not np.isfinite(values).all():
        raise InputError(flag, f"needs 16 finite numbers (a 4 x 4 matrix), got {values.size}")
    return tuple(float(v) for v in values)


def bag_options(args: argparse.Namespace) -> BagOptions:
    """The recording flags as :class:`BagOptions`, each value checked (exit 2 names the flag)."""
    from .dataset import BagOptions

    tol = args.pair_tolerance_ms
    if not (math.isfinite(tol) and 0 <= tol <= 1000):
        raise InputError("--pair-tolerance-ms", f"{tol} is not between 0 and 1000 ms")
    if args.world_from_odom and args.first_pose:
        raise InputError("--first-pose", "give --world-from-odom or --first-pose, not both")
    return BagOptions(
        camera=Camera(args.camera),
        colour_topic=args.colour_topic,
        depth_topic=args.depth_topic,
        info_topic=args.info_topic,
        odom_topic=args.odom_topic,
        tolerance_ms=tol,
        fixed_frame=args.fixed_frame,
        world_from_odom=read_matrix(args.world_from_odom, "--world-from-odom") if args.world_from_odom else None,
        first_pose_world=read_matrix(args.first_pose, "--first-pose") if args.first_pose else None,
    )

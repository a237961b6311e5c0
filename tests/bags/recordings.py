"""Helpers that change recordings message by message (broken bags for the reader's tests)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def rewrite(src: Path, dst: Path, change, retype: dict[str, tuple[str, str]] | None = None) -> Path:
    """Copy a rosbag2 recording message by message through ``change(topic, log_ns, raw, msgtype)``, which returns
    the (log_ns, raw) pairs to write in its place (none: the message is dropped); ``retype``: topic -> (the topic
    and message type it is written as; ``change`` gives that type's bytes)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    from parkingtwin.bags.dataset import open_reader
    from parkingtwin.bags.exposure import METADATA_DEFINITION, METADATA_TYPE

    ts = get_typestore(Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg(METADATA_DEFINITION, METADATA_TYPE))  # RealSense's metadata
    with open_reader(src) as r, Writer(dst, version=8, storage_plugin=StoragePlugin.MCAP) as w:
        retype = retype or {}
        conns = {c.topic: w.add_connection(*retype.get(c.topic, (c.topic, c.msgtype)), typestore=ts)
                 for c in r.connections}
        for c, t, raw in r.messages():
            for t2, raw2 in change(c.topic, t, bytes(raw), c.msgtype):
                w.write(conns[c.topic], t2, raw2)
    return dst


def restamp(raw: bytes, msgtype: str, ns: int) -> bytes:
    """The message with its header stamp set to ``ns``."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    msg = ts.deserialize_cdr(raw, msgtype)
    msg.header.stamp.sec, msg.header.stamp.nanosec = ns // 10**9, ns % 10**9
    return bytes(ts.serialize_cdr(msg, msgtype))


def world_tuple(path: Path) -> tuple[float, ...]:
    return tuple(np.loadtxt(path).reshape(-1))

"""A recording's topics put on zenoh as a ROS 2 robot's would be (``parkingtwin ros-play``): each message's CDR
payload on its rmw_zenoh or zenoh-bridge-ros2dds key, at the recorded pace. For trying ``ros-robot`` and a
deployment without the robot; /tf_static is also answered to late subscribers' queries, as a transient-local
topic's publication cache answers them."""

from __future__ import annotations

import time
from pathlib import Path

import zenoh
from tqdm import tqdm

from parkingtwin.bags.dataset import open_reader, read_errors
from parkingtwin.errors import InputError

from .robot import wait_for_worker
from .ros import KeyStyle, ros_key

__all__ = ["play"]


def _hash(ts, msgtype: str) -> str:
    from rosbags.typesys import TypesysError

    try:
        return ts.hash_rihs01(msgtype)
    except (TypesysError, KeyError):  # a type the store cannot hash: rmw_zenoh's keys still need a chunk there
        return "RIHS01_" + "0" * 64


def play(session: zenoh.Session, bag: str | Path, style: KeyStyle = KeyStyle.RMW_ZENOH, domain: int = 0,
         speed: float | None = 1.0, wait_s: float = 30.0, progress: bool = False) -> dict:
    """Publish every message of ``bag`` (``speed`` x the recorded pace; None: as fast as the link takes them), after
    someone subscribes to its first image topic. Returns the messages sent per topic."""
    try:
        reader = open_reader(bag)
        reader.open()
    except read_errors() as exc:
        raise InputError(bag, f"not a readable ROS bag ({exc.__class__.__name__}: {exc})") from None
    ts, sent, static = reader.typestore, {}, []
    pubs = {c.id: session.declare_publisher(ros_key(style, c.topic, c.msgtype, domain, _hash(ts, c.msgtype)),
                                            congestion_control=zenoh.CongestionControl.BLOCK)
            for c in reader.connections}
    static_key = ros_key(style, "/tf_static", "tf2_msgs/msg/TFMessage", domain, _hash(ts, "tf2_msgs/msg/TFMessage"))
    cache = session.declare_queryable(static_key, lambda q: [q.reply(static_key, m) for m in static])
    images = [c for c in reader.connections if "Image" in c.msgtype]
    try:
        if images and not wait_for_worker(pubs[images[0].id], wait_s):
            raise InputError(ros_key(style, images[0].topic, domain=domain), f"no subscriber within {wait_s:.0f} s",
                             "start `parkingtwin ros-robot` first")
        t0, first = time.perf_counter(), None
        for conn, log_ns, raw in tqdm(reader.messages(), total=reader.message_count, desc="play", unit="msg",
                                      disable=not progress):
            first = log_ns if first is None else first
            if speed:
                delay = t0 + (log_ns - first) / 1e9 / speed - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            payload = bytes(raw) if reader.is2 else bytes(ts.ros1_to_cdr(raw, conn.msgtype))
            if conn.topic == "/tf_static":
                static.append(payload)
            pubs[conn.id].put(payload)
            sent[conn.topic] = sent.get(conn.topic, 0) + 1
        seconds = time.perf_counter() - t0
    finally:
        cache.undeclare()
        for p in pubs.values():
            p.undeclare()
        reader.close()
    return {"bag": str(bag), "keys": KeyStyle(style).value, "sent": sent, "seconds": round(seconds, 3)}

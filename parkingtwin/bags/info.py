"""What a recording holds and what ``reconstruct`` would take from it (``parkingtwin bag-info``)."""

from __future__ import annotations

from pathlib import Path

from parkingtwin.errors import InputError

from .dataset import BagDataset, BagOptions, open_reader, read_errors

__all__ = ["bag_info"]


def bag_info(path: str | Path, options: BagOptions | None = None) -> dict:
    """The topics (type, count, rate) with the role each would play, and the frames the recording gives (or,
    instead, the problem that keeps it from giving any: ``problem``)."""
    try:
        with open_reader(path) as r:
            span = max(r.duration, 1) / 1e9
            topics = [{"topic": c.topic, "type": c.msgtype, "count": c.msgcount,
                       "rate_hz": round((c.msgcount - 1) / span, 2) if c.msgcount > 1 else 0.0}
                      for c in sorted(r.connections, key=lambda c: c.topic)]
            messages, duration = r.message_count, r.duration / 1e9
    except read_errors() as exc:
        raise InputError(path, f"not a readable ROS bag ({exc.__class__.__name__}: {exc})",
                         "give a rosbag2 folder (metadata.yaml), an .mcap or .db3 file, or ROS 1 .bag files") from None
    info = {"bag": str(path), "duration_s": round(duration, 3), "messages": messages, "topics": topics,
            "frames": None, "problem": None}
    try:
        ds = BagDataset(path, options or BagOptions())
    except InputError as exc:
        info["problem"], info["hint"] = exc.fault, exc.hint
        for t in topics:
            t["use"] = "tf" if t["topic"] in ("/tf", "/tf_static") else ""
        return info
    use = {v: k for k, v in ds.topics.items() if v}
    for t in topics:
        t["use"] = use.get(t["topic"], "tf" if t["topic"] in ("/tf", "/tf_static") else "")
    info |= {"frames": len(ds), "skipped": ds.skipped, "selected": ds.topics, "camera_frame": ds.camera_frame,
             "fixed_frame": ds.fixed_frame, "camera": {"width": ds.K.width, "height": ds.K.height, "fx": ds.K.fx,
                                                       "fy": ds.K.fy, "cx": ds.K.cx, "cy": ds.K.cy}}
    ds.close()
    return info

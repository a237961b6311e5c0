"""A robot: replays a dataset's frames onto its frame key, with congestion control BLOCK (nothing dropped in
transit), keeping each frame until the workers' commits hold it and sending it again when they do not
(service/acks.py)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import msgpack
import zenoh
from tqdm import tqdm

from parkingtwin.datasets import dataset_map, known_photometry, open_dataset
from parkingtwin.errors import InputError
from parkingtwin.params import ServiceParams

from .acks import AckPolicy, Keeper
from .keys import Keys
from .messages import FrameHeader, encode_frame

__all__ = ["ReplayOptions", "check_worker_map", "replay", "wait_for_worker"]


def wait_for_worker(publisher: zenoh.Publisher, timeout_s: float) -> bool:
    """True once a subscriber matches the publisher (zenoh does not keep frames put before anyone listens)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if publisher.matching_status.matching:
            return True
        time.sleep(0.05)
    return False


def _flush(session: zenoh.Session, keys: Keys, timeout_s: float = 2.0) -> None:
    """Wait until the frames put are on their way: a put returns once the frame is queued, and a session closed at
    once may drop the last (a worker once received 29 of 30). A query goes behind them on the same link; its replies
    come back after the frames left."""
    for _ in session.get(keys.status("*"), timeout=timeout_s):
        pass


def check_worker_map(session: zenoh.Session, keys: Keys, dataset: str | Path, timeout_s: float = 5.0) -> dict | None:
    """The dataset's map record (``map.json``), checked against the map every worker of the floor holds (its
    manifest); InputError on a mismatch, before a frame is sent. None when the dataset has no record."""
    record = dataset_map(dataset) if Path(dataset).is_dir() else None
    if record is None:
        return None
    for reply in session.get(keys.manifest, timeout=timeout_s):
        if reply.ok is None:
            continue
        try:
            held = msgpack.unpackb(reply.ok.payload.to_bytes(), raw=False).get("map") or {}
        except (ValueError, AttributeError, msgpack.UnpackException):
            continue
        if record.get("sha256") and held.get("sha256") and record["sha256"] != held["sha256"]:
            raise InputError(dataset, f"was recorded on {record['map']} ({record['sha256'][:12]}); the worker's store "
                             f"holds another map ({held.get('source')}, {held['sha256'][:12]})",
                             "send it to a worker of this lot, or build the worker's store from the dataset's map")
        if (
            record.get("level") is not None
            and held.get("level") is not None
            and str(record["level"]) != str(held["level"])
        ):
            raise InputError(dataset, f"was recorded on level {record['level']}; the worker's store holds level "
                             f"{held['level']}", "give the worker a store of the dataset's level")
    return record


@dataclass(frozen=True)
class ReplayOptions:
    """How a robot replays a recording. ``rate`` frames per second (None: as fast as the link takes them);
    ``frames`` (None: all); ``loops``: times through them (seq = the frame index plus ``loop * len(dataset)``, for
    soak tests); ``wait_s`` for a worker to subscribe; ``max_bytes``: a worker's message limit (a frame over it is
    not sent but counted under ``oversize``). Reading: ``camera_height_m`` and ``level`` as in
    :func:`parkingtwin.datasets.wheeled_pose`, ``bag`` (a :class:`parkingtwin.bags.BagOptions` for a ROS
    recording), ``photometric``: the colour at the reference exposure where the dataset calibrates it
    (``exposure_ev`` 0 in the frame), else as recorded (the worker estimates the exposure); ``acks``: how frames are
    kept until the workers hold them, and how long the end waits for that."""

    rate: float | None = 30.0
    frames: range | None = None
    colour_codec: str = "jpeg"
    wait_s: float = 30.0
    progress: bool = False
    loops: int = 1
    max_bytes: int = ServiceParams().max_message_bytes
    camera_height_m: float | None = None
    level: bool = False
    bag: object = None
    photometric: bool = True
    acks: AckPolicy = AckPolicy()


def replay(session: zenoh.Session, dataset: str | Path, keys: Keys, robot: str,
           options: ReplayOptions = ReplayOptions()) -> dict:
    """Publish frames of an ICPARK-layout dataset or a ROS recording as robot ``robot``, as ``options`` say.
    Returns what was sent."""
    o = options
    rate, colour_codec, wait_s, max_bytes = o.rate, o.colour_codec, o.wait_s, o.max_bytes
    ds = open_dataset(dataset, camera_height_m=o.camera_height_m, level=o.level, bag=o.bag, photometric=o.photometric)
    known = known_photometry(ds)[0]
    one = o.frames if o.frames is not None else range(len(ds))
    if one.stop > len(ds):
        raise InputError("--frames", f"{one.start}:{one.stop} reaches past the dataset's {len(ds)} frames",
                         f"use a STOP of at most {len(ds)}")
    todo = [(loop * len(ds) + i, i) for loop in range(o.loops) for i in one]
    pub = session.declare_publisher(keys.frames(robot), congestion_control=zenoh.CongestionControl.BLOCK,
                                    priority=zenoh.Priority.DATA)
    token = session.liveliness().declare_token(keys.frames(robot))
    keeper = Keeper(session, keys, robot, pub, o.acks)
    try:
        if not wait_for_worker(pub, wait_s):
            raise InputError(keys.frames(robot), f"no worker subscribed within {wait_s:.0f} s",
                             "start `parkingtwin worker` and give the robot its --connect endpoint")
        record = check_worker_map(session, keys, dataset) or {}
        keeper.start()
        t0 = time.perf_counter()
        encode_s, sent, nbytes, oversize = 0.0, 0, 0, 0
        for n, (seq, i) in enumerate(tqdm(todo, desc=f"robot {robot}", unit="frame", disable=not o.progress)):
            if rate:
                delay = t0 + n / rate - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            t = time.perf_counter()
            # the colour at the reference exposure where the dataset says how (and the frame says so), else as recorded
            header = FrameHeader(keys.site, keys.floor, robot, seq, map_sha256=record.get("sha256"),
                                 map_level=record.get("level"))
            msg = encode_frame(header, ds.pose(i), ds.K, ds.colour(i), ds.raw_depth(i), ds.depth_scale,
                               exposure_ev=0.0 if ds.names[i] in known else None, colour_codec=colour_codec)
            encode_s += time.perf_counter() - t
            if len(msg) > max_bytes:  # a worker refuses it, or zenoh drops it before the worker sees it
                oversize += 1
                continue
            pub.put(msg)
            keeper.sent(seq, msg)
            sent += 1
            nbytes += len(msg)
        seconds = time.perf_counter() - t0
        _flush(session, keys)
        acks = keeper.finish(progress=o.progress)
    finally:
        keeper.stop()  # (an error or an interrupt: no wait for the last frames)
        token.undeclare()
        pub.undeclare()
    return {"robot": robot, "frames_sent": sent, "oversize": oversize, "first": todo[0][0] if todo else None,
            "last": todo[-1][0] if todo else None, "seconds": round(seconds, 3),
            "fps": round(sent / max(seconds, 1e-9), 2), "encode_ms": round(1000 * encode_s / max(sent, 1), 2),
            "kb_per_frame": round(nbytes / 1024 / max(sent, 1), 1), "acks": acks}

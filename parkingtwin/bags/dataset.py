"""A ROS recording as a frame sequence: rosbag2 (MCAP or sqlite3, a directory or the one file) and ROS 1 ``.bag``
files, read with ``rosbags`` (no ROS installation).

One pass indexes the recording (header stamps, CameraInfo, /tf, /tf_static and the odometry topic; image data is
not decoded); colour and depth are paired by header stamp within a tolerance, and each pair's camera pose is the
tf chain from the fixed frame to the colour image's frame at its stamp, interpolated. Frames are then decoded in
order as they are read, one pair at a time (constant memory).
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from parkingtwin.binning import bin_frame
from parkingtwin.datasets import Frame, WheeledPoses
from parkingtwin.errors import InputError
from parkingtwin.imageio import image_fault
from parkingtwin.photometric import Photometric

from .exposure import exposure_of
from .images import CameraModel, ImageFault, camera_of, colour_of, depth_of
from .poses import PairPoses
from .register import register_depth
from .tf import TransformBuffer
from .topics import IMAGE_TYPES, Camera, ImageKind, image_kind, select_topics

__all__ = ["BagDataset", "BagOptions", "add_tf", "bag_paths", "is_bag", "open_reader"]

_BAG_SUFFIXES = (".bag", ".mcap", ".db3")


@dataclass(frozen=True)
class BagOptions:
    """How to read a recording: the camera preset, topic overrides (None: the preset's), the pairing tolerance, the
    fixed frame poses are taken in (None: ``map``, else ``odom``, else the root of the camera's tf tree) and the
    world-from-fixed-frame transform (None: the identity; the world is the map's metric frame)."""

    camera: Camera = Camera.GENERIC
    colour_topic: str | None = None
    depth_topic: str | None = None
    info_topic: str | None = None
    odom_topic: str | None = None
    tolerance_ms: float = 20.0
    fixed_frame: str | None = None
    world_from_odom: tuple[float, ...] | None = None  # 16 numbers, row-major
    first_pose_world: tuple[float, ...] | None = None  # the first frame's pose in the world (first_pose_osm.txt)

    def record(self) -> dict:
        return {k: (v.value if isinstance(v, Camera) else v) for k, v in asdict(self).items()}


def is_bag(path: str | Path) -> bool:
    """A rosbag2 directory (metadata.yaml, or .mcap/.db3 files), one .mcap/.db3 file, or ROS 1 .bag file(s)."""
    p = Path(path)
    if p.is_file():
        return p.suffix in _BAG_SUFFIXES
    return p.is_dir() and ((p / "metadata.yaml").is_file() or any(p.glob("*.mcap")) or any(p.glob("*.db3"))
                           or any(p.glob("*.bag")))


def bag_paths(path: str | Path) -> list[Path]:
    """What ``rosbags``' AnyReader opens: the ROS 1 .bag files of a folder, else the path itself."""
    p = Path(path)
    if p.is_dir() and not (p / "metadata.yaml").is_file():
        bags = sorted(p.glob("*.bag"))
        if bags:
            return bags
        files = sorted(p.glob("*.mcap")) + sorted(p.glob("*.db3"))
        if len(files) == 1:
            return files
    return [p]


def open_reader(path: str | Path):
    """An open-able ``rosbags`` AnyReader of the recording (ROS 2 messages a bag does not define: Humble's)."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    return AnyReader(bag_paths(path), default_typestore=get_typestore(Stores.ROS2_HUMBLE))


def read_errors() -> tuple[type[Exception], ...]:
    """What rosbags raises for a damaged recording or message (its readers' and deserialisers' own types, and
    OSError/EOFError for a file cut short)."""
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Reader1Error
    from rosbags.rosbag2 import ReaderError as Reader2Error
    from rosbags.serde import SerdeError

    return AnyReaderError, Reader1Error, Reader2Error, SerdeError, OSError, EOFError


def stamp_ns(header) -> int:
    """A ROS header's stamp in nanoseconds."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def add_tf(buf: TransformBuffer, msg, static: bool) -> None:
    """A TFMessage's transforms into ``buf`` (ValueError for a NaN one)."""
    for tr in msg.transforms:
        t, r = tr.transform.translation, tr.transform.rotation
        buf.add(tr.header.frame_id, tr.child_frame_id, stamp_ns(tr.header), (t.x, t.y, t.z), (r.x, r.y, r.z, r.w),
                static=static)


def add_transforms(buf: TransformBuffer, role: str, msg, topic: str) -> None:
    """A ``tf``, ``tf_static`` or ``odom`` message into ``buf`` (ValueError for a NaN transform)."""
    if role == "odom":
        add_odometry(buf, msg, topic)
    else:
        add_tf(buf, msg, role == "tf_static")


def add_odometry(buf: TransformBuffer, msg, topic: str) -> None:
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    buf.add(msg.header.frame_id, msg.child_frame_id, stamp_ns(msg.header), (p.x, p.y, p.z), (o.x, o.y, o.z, o.w),
            source=topic)


@dataclass
class _Index:
    """What the indexing pass found: per topic, (stamp ns, frame id, ordinal in the topic, log time ns)."""

    colour: list[tuple[int, str, int, int]] = field(default_factory=list)
    depth: list[tuple[int, str, int, int]] = field(default_factory=list)
    info: CameraModel | None = None
    depth_info: CameraModel | None = None
    tf: TransformBuffer = field(default_factory=TransformBuffer)
    skipped: dict[str, int] = field(default_factory=dict)
    logs: dict[str, list[int]] = field(default_factory=lambda: {"colour": [], "depth": []})  # every message's log ns
    exposure: list[tuple[int, float]] = field(default_factory=list)  # the driver's (stamp ns, exposure x gain)

    def skip(self, why: str) -> None:
        self.skipped[why] = self.skipped.get(why, 0) + 1


def _image_ok(msg) -> bool:
    """Cheap checks that an image message will decode: a compressed image is not truncated, a raw one has its
    bytes (the pixels are only decoded when the frame is read)."""
    if hasattr(msg, "format"):
        data = bytes(msg.data[12:]) if "compresseddepth" in msg.format.replace(" ", "").lower() else bytes(msg.data)
        return len(data) > 0 and image_fault(data) is None
    return int(msg.height) > 0 and len(msg.data) >= int(msg.step) * int(msg.height) > 0


class BagDataset(PairPoses, WheeledPoses):
    """Frames of a ROS recording with the interface of :class:`parkingtwin.datasets.IcparkDataset`: ``K``,
    ``names`` (the colour stamps in ns), ``len``, ``pose(i)``, ``frame(i, bin)``, ``colour(i)``, ``raw_depth(i)``
    (uint16 mm, ``depth_scale`` 1000), ``sequence_id``; ``skipped``: frames left out, counted by reason."""

    depth_scale = 1000.0
    photometric: Photometric | None = None  # the driver's exposure report, undone (``photometric``)

    def __init__(self, path: str | Path, options: BagOptions = BagOptions(), camera_height_m: float | None = None,
                 level: bool = False, photometric: bool = True) -> None:
        self.root, self.options, self.use_photometric = Path(path), options, photometric
        self.camera_height_m, self.level = camera_height_m, level
        if not self.root.exists():
            raise InputError(self.root, "no such recording")
        try:
            self._reader = open_reader(self.root)
            self._reader.open()
        except read_errors() as exc:
            raise InputError(
                self.root,
                f"not a readable ROS bag ({exc.__class__.__name__}: {exc})",
                "give a rosbag2 folder (metadata.yaml), an .mcap or .db3 file, or ROS 1 .bag files",
            ) from None
        self.topics = self._select()
        types = {c.topic: c.msgtype for c in self._reader.connections}
        self._types = {"colour": types[self.topics["colour"]], "depth": types[self.topics["depth"]]}
        self._next = 0
        self._index = self._scan()
        self._pair()
        self._cursor = None
        self._last: tuple[int, np.ndarray, np.ndarray] | None = None

    # ---- indexing
    def _select(self) -> dict[str, str | None]:
        o = self.options
        types = {c.topic: c.msgtype for c in self._reader.connections}
        got = select_topics(types, o.camera, o.colour_topic, o.depth_topic, o.info_topic, o.odom_topic,
                            self._image_kinds())
        listing = ", ".join(f"{t} ({ty.split('/')[-1]})" for t, ty in sorted(types.items())) or "none"
        for role, flag, given in (
            ("colour", "--colour-topic", o.colour_topic),
            ("depth", "--depth-topic", o.depth_topic),
            ("info", "--info-topic", o.info_topic),
            ("odom", "--odom-topic", o.odom_topic),
        ):
            if got[role] is None and (given or role != "odom"):
                what = f"the topic {given!r}" if given else f"{role} topic for the {Camera(o.camera).value} preset"
                raise InputError(self.root, f"has no {what} (topics: {listing})",
                                 f"name it with {flag} (parkingtwin bag-info lists each topic with its type and rate)")
        return got

    def _image_kinds(self, within: int = 5000) -> dict[str, ImageKind]:
        """What each image topic holds, by its first readable message among the recording's first ``within``
        messages (a topic not reached there is chosen by its name)."""
        conns = [c for c in self._reader.connections if c.msgtype in IMAGE_TYPES]
        topics, kinds = {c.topic for c in conns}, {}
        for k, (conn, _, raw) in enumerate(self._reader.messages(conns)):
            if k >= within or len(kinds) == len(topics):
                break
            if conn.topic not in kinds:
                try:
                    kinds[conn.topic] = image_kind(self._reader.deserialize(raw, conn.msgtype))
                except read_errors():  # a broken first message: the next one says
                    continue
        return kinds

    def _scan(self) -> _Index:
        idx, r, t = _Index(), self._reader, self.topics
        roles = {t["colour"]: "colour", t["depth"]: "depth", t["info"]: "info", "/tf": "tf", "/tf_static": "tf_static"}
        if t["odom"]:
            roles[t["odom"]] = "odom"
        if t["depth_info"]:
            roles[t["depth_info"]] = "depth_info"
        if t["metadata"]:
            roles[t["metadata"]] = "metadata"
        conns = [c for c in r.connections if c.topic in roles]
        ordinal = {"colour": 0, "depth": 0}
        for conn, log_ns, raw in r.messages(conns):
            role = roles[conn.topic]
            if role in idx.logs:
                idx.logs[role].append(log_ns)
            try:
                msg = r.deserialize(raw, conn.msgtype)
            except read_errors():  # a truncated or garbled message
                idx.skip(f"broken {role} message")
                if role in ordinal:
                    ordinal[role] += 1
                continue
            try:
                self._take(idx, role, msg, conn.topic, ordinal, log_ns)
            except (ValueError, ImageFault) as exc:
                if role in ("info", "depth_info"):
                    raise InputError(f"{self.root}:{conn.topic}", str(exc)) from None
                idx.skip(f"broken {role} message")
            if role in ordinal:
                ordinal[role] += 1
        if idx.info is None:
            raise InputError(f"{self.root}:{t['info']}", "no readable CameraInfo message")
        return idx

    def _take(self, idx: _Index, role: str, msg, topic: str, ordinal: dict, log_ns: int) -> None:
        if role in ("colour", "depth"):
            if not _image_ok(msg):
                raise ImageFault("truncated")
            getattr(idx, role).append((stamp_ns(msg.header), msg.header.frame_id.lstrip("/"), ordinal[role], log_ns))
        elif role == "info" and idx.info is None:
            idx.info = camera_of(msg)
        elif role == "depth_info" and idx.depth_info is None:
            idx.depth_info = camera_of(msg)
        elif role in ("tf", "tf_static", "odom"):
            add_transforms(idx.tf, role, msg, topic)
        elif role == "metadata":
            idx.exposure.append((stamp_ns(msg.header), exposure_of(msg.json_data)))

    # ---- pairing and poses
    def _pair(self) -> None:
        idx, o = self._index, self.options
        if not idx.colour:
            raise InputError(f"{self.root}:{self.topics['colour']}", "no readable colour image")
        if not idx.depth:
            raise InputError(f"{self.root}:{self.topics['depth']}", "no readable depth image")
        colour, last = [], None
        for c in idx.colour:  # a clock that goes back (or repeats) is a frame out of order: left out, counted
            if last is not None and c[0] <= last:
                idx.skip("colour stamp not after the previous one")
                continue
            colour.append(c)
            last = c[0]
        cs = np.array([c[0] for c in colour], np.int64)
        dorder = np.argsort([d[0] for d in idx.depth], kind="stable")
        ds = np.array([idx.depth[k][0] for k in dorder], np.int64)
        j = np.searchsorted(ds, cs)
        lo, hi = np.clip(j - 1, 0, len(ds) - 1), np.clip(j, 0, len(ds) - 1)
        near = np.where(np.abs(ds[lo] - cs) <= np.abs(ds[hi] - cs), lo, hi)
        paired = np.abs(ds[near] - cs) <= o.tolerance_ms * 1e6
        idx.skipped["no depth within tolerance"] = int((~paired).sum())
        keep = np.flatnonzero(paired)
        if len(keep) == 0:
            gap = float(np.abs(ds[near] - cs).min()) / 1e6
            raise InputError(f"{self.root}:{self.topics['depth']}", f"no colour image has a depth image within "
                             f"{o.tolerance_ms:g} ms of its stamp (the closest are {gap:.1f} ms apart)",
                             "raise --pair-tolerance-ms if the camera stamps its colour and depth apart")
        self._colour = [colour[k] for k in keep]
        self._depth = [idx.depth[dorder[near[k]]] for k in keep]
        self._poses(cs[keep])
        idx.skipped = {k: v for k, v in idx.skipped.items() if v}

    # ---- the IcparkDataset interface
    def __len__(self) -> int:
        return len(self._colour)

    @property
    def skipped(self) -> dict[str, int]:
        return dict(self._index.skipped)

    @property
    def sequence_id(self) -> str:
        """``seq-`` and 12 hex digits of the sha256 of the topics, the stamps and the poses."""
        h = hashlib.sha256(repr(sorted(self.topics.items())).encode())
        h.update(np.array([int(n) for n in self.names], np.int64).tobytes())
        h.update(np.round(self._T, 6).tobytes())
        return "seq-" + h.hexdigest()[:12]

    def raw_pose(self, i: int) -> np.ndarray:
        return self._T[i].copy()

    def report(self) -> dict:
        return {"frames": len(self), "topics": self.topics, "skipped": self.skipped, **self.options.record()}

    def frame(self, i: int, bin: int = 1) -> Frame:
        """Frame ``i`` (at the reference exposure where the driver reported its exposure); with ``bin`` b > 1
        binned b x b, with its camera in ``Frame.K``."""
        rgb, depth = self._read(i)
        if self.photometric is not None:
            rgb = self.photometric.correct(rgb, self.names[i])
        if bin <= 1:
            return Frame(i, rgb, depth, self.pose(i))
        rgb, depth, K = bin_frame(rgb, depth, self.K, bin)
        return Frame(i, rgb, depth, self.pose(i), K)

    def colour(self, i: int, corrected: bool = True) -> np.ndarray:
        """(H, W, 3) uint8 sRGB of frame ``i``, at the reference exposure where the driver reported its exposure
        (and ``corrected``)."""
        rgb = self._read(i)[0]
        return self.photometric.correct(rgb, self.names[i]) if corrected and self.photometric is not None else rgb

    def raw_depth(self, i: int) -> np.ndarray:
        """(H, W) uint16 millimetres of frame ``i`` (0 invalid; beyond 65.535 m clipped)."""
        d = self._read(i)[1]
        return np.clip(np.rint(d * 1000.0), 0, 65535).astype(np.uint16)

    # ---- reading frames in order
    def _read(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        if self._last is not None and self._last[0] == i:
            return self._last[1], self._last[2]
        if not 0 <= i < len(self):
            raise IndexError(i)
        if self._cursor is None or self._next != i:
            self._cursor = self._pairs_from(i)
        k, parts = next(self._cursor)
        self._next = k + 1
        rgb, depth = self._decode(k, parts)
        self._last = (k, rgb, depth)
        return rgb, depth

    def _pairs_from(self, start: int):
        """(pair index, {"colour": raw, "depth": raw}) from pair ``start`` on, in order, read from the recording
        from the first of its two messages on (a pair's partner may come later: held until it does)."""
        r, t, idx = self._reader, self.topics, self._index
        role_of = {t["colour"]: "colour", t["depth"]: "depth"}
        first = min(self._colour[start][3], self._depth[start][3])
        ords = {role: int(np.searchsorted(idx.logs[role], first)) for role in ("colour", "depth")}
        needed: dict[tuple[str, int], list[int]] = {}
        for k in range(start, len(self)):
            needed.setdefault(("colour", self._colour[k][2]), []).append(k)
            needed.setdefault(("depth", self._depth[k][2]), []).append(k)
        held: dict[int, dict] = {}
        nxt = start
        for conn, _, raw in r.messages([c for c in r.connections if c.topic in role_of], start=first):
            role = role_of[conn.topic]
            for k in needed.get((role, ords[role]), ()):
                held.setdefault(k, {})[role] = raw
            ords[role] += 1
            while len(held.get(nxt, ())) == 2:
                yield nxt, held.pop(nxt)
                nxt += 1
            if len(held) > 256:
                raise InputError(self.root, "changed while it was read (a frame's messages were not found again)")
        raise InputError(self.root, f"ended before frame {nxt} of {len(self)} (was it changed while it was read?)")

    def _decode(self, k: int, parts: dict) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 3) uint8 and (H, W) float32 metres of pair ``k``, undistorted, depth registered to the colour."""
        r, idx, K = self._reader, self._index, self.K
        where = f"{self.root}:{self.topics['colour']}@{self.names[k]}"
        try:
            cmsg = r.deserialize(parts["colour"], self._types["colour"])
            dmsg = r.deserialize(parts["depth"], self._types["depth"])
            rgb = idx.info.undistort(colour_of(cmsg))
            if rgb.shape[:2] != (K.height, K.width):
                raise ImageFault(f"colour image {rgb.shape[1]} x {rgb.shape[0]} is not the CameraInfo's "
                                 f"{K.width} x {K.height}")
            depth = depth_of(dmsg)
            if self._T_cd is not None:
                depth = register_depth(idx.depth_info.undistort(depth, depth=True), idx.depth_info.K, K, self._T_cd[k])
            else:
                depth = idx.info.undistort(depth, depth=True)
            if depth.shape != rgb.shape[:2]:
                raise ImageFault(f"depth image {depth.shape[1]} x {depth.shape[0]} is not the colour image's size "
                                 "(is it registered to the colour camera?)")
        except ImageFault as exc:
            raise InputError(where, str(exc)) from None
        except (*read_errors(), cv2.error, ValueError) as exc:  # a message that indexed but does not decode
            raise InputError(where, f"the message does not decode ({exc.__class__.__name__}: {exc})") from None
        return np.ascontiguousarray(rgb), depth

    def close(self) -> None:
        self._cursor = None
        self._reader.close()

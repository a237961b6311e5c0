"""Frame sequences on disk: the ICPARK layout (what the paper's code reads, and what the sim writes).

ICPARK layout: ``pose/NNNN.txt`` (4x4, relative to the first frame), ``first_pose_osm.txt`` (4x4, the first frame
in the aligned map world; the world pose of frame i is ``first_pose_osm @ pose_i``, as the authors compose them),
``color/NNNN.png``, ``depth/NNNN.png`` (uint16 mm, 0 invalid), ``K_rectified.npz`` (K, W, H).
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np

from .binning import bin_frame
from .camera import Intrinsics, intrinsics_fault
from .errors import InputError
from .imageio import image_fault
from .photometric import Photometric, read_photometric

if TYPE_CHECKING:
    from .frame_source import FrameSource

__all__ = [
    "WRITING",
    "FolderFrames",
    "Frame",
    "IcparkDataset",
    "TumDataset",
    "WheeledPoses",
    "check_pose",
    "dataset_map",
    "known_photometry",
    "mount_rotation",
    "open_dataset",
    "sequence_id",
    "wheeled_pose",
]

# a sequence's writer (``parkingtwin sim``) keeps this file in its folder until the last file is written
WRITING = "WRITING"


@dataclass
class Frame:
    index: int
    rgb: np.ndarray  # (H, W, 3) uint8 sRGB
    depth: np.ndarray  # (H, W) float32 metres, 0 invalid
    T_wc: np.ndarray  # (4, 4)
    K: Intrinsics | None = None  # the frame's camera where it differs from the dataset's (a binned frame)


def check_pose(T: np.ndarray, source: str) -> np.ndarray:
    """A 4x4 rigid transform, or InputError naming ``source``."""
    T = np.asarray(T, float)
    if T.shape != (4, 4):
        raise InputError(source, f"a pose must be 4x4, got shape {T.shape}")
    if not np.isfinite(T).all():
        raise InputError(source, "the pose has NaN or infinite values")
    R = T[:3, :3]
    if (
        not np.allclose(R @ R.T, np.eye(3), atol=1e-4)
        or np.linalg.det(R) < 0.999
        or not np.allclose(T[3], [0, 0, 0, 1])
    ):
        raise InputError(source, "the pose's rotation is not a proper rotation (or its last row is not 0 0 0 1)")
    return T


def mount_rotation(T_wc: np.ndarray) -> np.ndarray:
    """(3, 3) the camera's fixed tilt on its robot: its rotation relative to the same camera made level (heading
    kept), from one pose (the first of a sequence). :func:`wheeled_pose` puts it back on every levelled pose."""
    T = np.array(T_wc, float)
    return wheeled_pose(T, level=True)[:3, :3].T @ T[:3, :3]


def wheeled_pose(T_wc: np.ndarray, camera_height_m: float | None = None, level: bool = False,
                 mount: np.ndarray | None = None) -> np.ndarray:
    """What a wheeled robot's odometry can be trusted with: the camera at a fixed height above the floor, and/or
    level (roll and pitch removed: the optical axis horizontal, image y pointing down, the heading kept), then
    tilted by the camera's fixed ``mount`` rotation (3, 3) when given (:func:`mount_rotation`): only the drift of
    roll and pitch goes, not the pitch the camera is mounted at.

    T_wc: (4, 4) camera-to-world, OpenCV camera; world z up.
    """
    T = np.array(T_wc, float)
    if level:
        fwd = T[:3, 2].copy()
        fwd[2] = 0.0
        n = np.linalg.norm(fwd)
        if n < 1e-9:  # looking straight up or down: the heading is the image's up direction
            fwd = -T[:3, 1].copy()
            fwd[2] = 0.0
            n = np.linalg.norm(fwd)
        z = fwd / n
        y = np.array([0.0, 0.0, -1.0])
        T[:3, :3] = np.column_stack([np.cross(y, z), y, z])
        if mount is not None:
            T[:3, :3] = T[:3, :3] @ mount
    if camera_height_m is not None:
        T[2, 3] = camera_height_m
    return T


def sequence_id(root: str | Path) -> str:
    """A stable name for a recorded sequence, distinct per sequence: ``seq-`` and 12 hex digits of the sha256 of its
    poses (first_pose_osm.txt and pose/*.txt in order, or a TUM pose.txt) and of its first and last colour images
    (two drives of the same route have the same poses). The frames of an offline run are logged under it, so that
    two sequences of the same lot merge without clashing and the same sequence fused twice is found out."""
    root = Path(root)
    h = hashlib.sha256()
    colour = sorted((root / "color").glob("*.png"))
    files = [root / "first_pose_osm.txt", *sorted((root / "pose").glob("*.txt")), root / "pose.txt", *colour[:1],
             *colour[-1:]]
    for f in files:
        if f.is_file():
            h.update(f.name.encode() + b"\0" + f.read_bytes())
    return "seq-" + h.hexdigest()[:12]


def dataset_map(root: str | Path) -> dict | None:
    """The map a sequence was recorded on: ``map.json`` (``map``: the file beside it, ``sha256``, ``level``,
    ``profile``; the sim writes it), else ``map.osm`` alone (its sha256, level unknown), else None."""
    root = Path(root)
    record = root / "map.json"
    if record.is_file():
        try:
            got = json.loads(record.read_text())
        except (OSError, ValueError) as exc:
            raise InputError(record, f"not readable JSON ({exc})") from None
        if not isinstance(got, dict) or not isinstance(got.get("map"), str):
            raise InputError(record, "needs at least {\"map\": \"FILE\"} (and sha256, level)")
        path = root / got["map"]
        got.setdefault("sha256", hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else None)
        return {"path": str(path), "level": None, **got}
    path = root / "map.osm"
    if path.is_file():
        return {"map": "map.osm", "path": str(path), "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
                "level": None}
    return None


def _read_image(path: Path, flags: int) -> np.ndarray:
    """An image file, decoded; InputError when it is missing, truncated or does not decode."""
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(path, f"cannot read the image ({exc.strerror or exc})") from None
    fault = image_fault(data)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags) if fault is None else None
    if img is None:
        raise InputError(path, fault or "not a readable image")
    return img


def _read_intrinsics(path: Path) -> Intrinsics:
    """``K_rectified.npz`` (K 3x3, W, H) as :class:`Intrinsics`, checked to be a pinhole camera."""
    try:
        k = np.load(path)
        K = np.asarray(k["K"], float)
        out = Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(k["W"]), int(k["H"]))
    except (OSError, KeyError, ValueError, IndexError, EOFError, zipfile.BadZipFile) as exc:
        raise InputError(path, f"cannot read the intrinsics ({exc.__class__.__name__}: {exc})",
                         "an .npz with K (3 x 3), W and H") from None
    fault = intrinsics_fault(out.fx, out.fy, out.cx, out.cy, out.width, out.height)
    if fault is not None:
        raise InputError(path, f"not a pinhole camera: {fault}")
    return out


class WheeledPoses:
    """``pose(i)``: ``raw_pose(i)`` with the wheeled-robot options ``camera_height_m`` and ``level``
    (:func:`wheeled_pose`), for a sequence class that sets those two attributes and defines ``raw_pose``."""

    camera_height_m: float | None = None
    level: bool = False
    _mount: np.ndarray | None = None  # the camera's fixed tilt, from the first pose (level mode)

    def raw_pose(self, i: int) -> np.ndarray:
        raise NotImplementedError

    def pose(self, i: int) -> np.ndarray:
        """(4, 4) frame ``i``'s pose with the wheeled-robot options; levelled poses keep the mount's tilt, taken from
        the first frame (its roll and pitch are the mount's; what changes after is drift)."""
        T = self.raw_pose(i)
        if not (self.level or self.camera_height_m is not None):
            return T
        if self.level and self._mount is None:
            self._mount = mount_rotation(self.raw_pose(0))
        return wheeled_pose(T, self.camera_height_m, self.level, self._mount if self.level else None)


class FolderFrames(WheeledPoses):
    """Frames stored as ``color/<name>.png`` and ``depth/<name>.png`` (uint16, ``depth_scale`` per metre) under
    ``root``, for a folder reader that sets ``root``, ``K``, ``names``, ``depth_scale`` and ``photometric`` and
    defines ``raw_pose``."""

    root: Path
    K: Intrinsics
    names: list[str]
    depth_scale: float = 1000.0
    photometric: Photometric | None = None
    _binned: dict[int, Photometric] | None = None  # the calibration per binning factor

    def __len__(self) -> int:
        return len(self.names)

    @property
    def sequence_id(self) -> str:
        return sequence_id(self.root)

    def colour(self, i: int, corrected: bool = True) -> np.ndarray:
        """(H, W, 3) uint8 sRGB of frame ``i``, photometrically corrected where the sequence has a calibration (and
        ``corrected``)."""
        name = self.names[i]
        cpath = self.root / "color" / f"{name}.png"
        bgr = _read_image(cpath, cv2.IMREAD_COLOR)
        if bgr.shape[:2] != (self.K.height, self.K.width):
            raise InputError(cpath, f"size {bgr.shape[1::-1]} differs from the intrinsics'")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)  # 1 ms where a reversed-axis copy takes 5
        if self.photometric is None or not corrected:
            return rgb
        return np.ascontiguousarray(self.photometric.correct(rgb, name))

    def raw_depth(self, i: int) -> np.ndarray:
        """(H, W) uint16 depth of frame ``i`` as stored (``depth_scale`` units per metre, 0 invalid)."""
        dpath = self.root / "depth" / f"{self.names[i]}.png"
        d = _read_image(dpath, cv2.IMREAD_UNCHANGED)
        if d.dtype != np.uint16 or d.ndim != 2:
            raise InputError(dpath, "not a 16-bit single-channel depth PNG")
        if d.shape != (self.K.height, self.K.width):
            raise InputError(dpath, f"size {d.shape[::-1]} differs from the colour image or the intrinsics")
        return d

    def frame(self, i: int, bin: int = 1) -> Frame:
        """Frame ``i``; with ``bin`` b > 1 binned b x b (:func:`parkingtwin.binning.bin_frame`) before the
        photometric correction, with its camera in ``Frame.K``."""
        depth = np.multiply(self.raw_depth(i), np.float32(1 / self.depth_scale), dtype=np.float32)
        if bin <= 1:
            return Frame(i, self.colour(i), depth, self.pose(i))
        rgb, depth, K = bin_frame(self.colour(i, corrected=False), depth, self.K, bin)
        if self.photometric is not None:
            if self._binned is None:
                self._binned = {}
            if bin not in self._binned:
                self._binned[bin] = self.photometric.binned(bin)
            rgb = np.ascontiguousarray(self._binned[bin].correct(rgb, self.names[i]))
        return Frame(i, rgb, depth, self.pose(i), K)


class IcparkDataset(FolderFrames):
    """A sequence in the ICPARK layout. ``camera_height_m`` and ``level`` apply :func:`wheeled_pose` to every pose
    (both off by default); with ``photometric``, frames come at the reference exposure without vignetting where the
    sequence has the camera's calibration (``parkingtwin.photometric``)."""

    def __init__(self, root: str | Path, depth_scale: float = 1000.0, camera_height_m: float | None = None,
                 level: bool = False, photometric: bool = True) -> None:
        self.camera_height_m, self.level = camera_height_m, level
        self.root = Path(root)
        if (self.root / WRITING).exists():  # a sequence half written reads as a shorter one: refused, not fused
            raise InputError(self.root, f"is still being written ({(self.root / WRITING).read_text().strip()})",
                             f"wait for it to finish; if that writer was stopped, write the sequence again (or "
                             f"delete {WRITING} to use the frames it has)")
        if not (self.root / "pose").is_dir():
            raise InputError(self.root, "not an ICPARK-layout dataset (no pose/ folder)")
        self.names = sorted(
            (p.stem for p in (self.root / "pose").glob("*.txt")), key=lambda s: int(s) if s.isdigit() else s
        )
        if not self.names:
            raise InputError(self.root / "pose", "no poses")
        self.K = _read_intrinsics(self.root / "K_rectified.npz")
        self._check_frames()
        first = self.root / "first_pose_osm.txt"
        if not first.is_file():
            raise InputError(first, "missing: the first frame's pose in the map (4 x 4)",
                             "write it (the 4 x 4 identity when the poses are in the map's frame already)")
        try:
            self.first = check_pose(np.loadtxt(first), str(first))
        except ValueError as exc:
            raise InputError(first, f"not a 4x4 matrix of numbers ({exc})") from None
        self.depth_scale = depth_scale
        self.photometric = (
            read_photometric(self.root, self.names, (self.K.height, self.K.width)) if photometric else None
        )

    def _check_frames(self) -> None:
        """Every colour image has its pose and its depth (a frame is never skipped for a missing file)."""
        poses = set(self.names)
        for folder in ("color", "depth"):
            have = {p.stem for p in (self.root / folder).glob("*.png")}
            for name, where, what in ((sorted(have - poses), "pose", ".txt"), (sorted(poses - have), folder, ".png")):
                if name:
                    raise InputError(self.root / where / f"{name[0]}{what}",
                                     f"missing ({len(name)} frames have no {where} file)",
                                     "every frame needs pose/N.txt, color/N.png and depth/N.png")

    def raw_pose(self, i: int) -> np.ndarray:
        """(4, 4) frame ``i``'s pose as recorded: ``first_pose_osm @ pose_i``."""
        path = self.root / "pose" / f"{self.names[i]}.txt"
        try:
            rel = np.loadtxt(path)
        except ValueError as exc:
            raise InputError(path, f"not a 4x4 matrix of numbers ({exc})") from None
        return self.first @ check_pose(rel, str(path))



class TumDataset(FolderFrames):
    """Frames with a TUM-style pose list: ``pose.txt`` lines ``tx ty tz qx qy qz qw`` (camera-to-world), one per frame,
    matching ``color/<n>.png`` and ``depth/<n>.png`` (uint16 mm) numbered from 1. Intrinsics are given; the recording
    has no photometric calibration."""

    def __init__(self, root: str | Path, K: Intrinsics, depth_scale: float = 1000.0, poses: str = "pose.txt",
                 camera_height_m: float | None = None, level: bool = False) -> None:
        self.root, self.K, self.depth_scale = Path(root), K, depth_scale
        self.camera_height_m, self.level = camera_height_m, level
        path = self.root / poses
        try:
            rows = np.loadtxt(path, ndmin=2)
        except (OSError, ValueError) as exc:
            raise InputError(path, f"cannot read the pose list ({exc})") from None
        if rows.shape[1] != 7:
            raise InputError(path, f"each line needs 7 numbers (tx ty tz qx qy qz qw), found {rows.shape[1]}")
        self.T = [_tum_pose(row, f"{path}:{k + 1}") for k, row in enumerate(rows)]
        self.names = [str(k + 1) for k in range(len(self.T))]

    def raw_pose(self, i: int) -> np.ndarray:
        return self.T[i].copy()


def _tum_pose(row: np.ndarray, source: str) -> np.ndarray:
    """(4, 4) from a TUM line ``tx ty tz qx qy qz qw``; InputError naming ``source`` for a quaternion that is not a
    finite unit one."""
    tx, ty, tz, qx, qy, qz, qw = row
    q = np.array([qx, qy, qz, qw])
    if not np.isfinite(q).all() or abs(np.linalg.norm(q) - 1) > 1e-3:
        raise InputError(source, "the quaternion is not a finite unit quaternion")
    x, y, z, w = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, (tx, ty, tz)
    return check_pose(T, source)


def known_photometry(ds: FrameSource) -> tuple[frozenset[str], bool]:
    """What of a sequence's photometry its reader undoes from the recording's own calibration: the names of the frames
    whose exposure it gives (their colours come at the reference exposure), and whether it gives the vignetting.
    The rest is estimated against the twin (:mod:`parkingtwin.selfcal`)."""
    cal = getattr(ds, "photometric", None)
    if cal is None:
        return frozenset(), False
    return frozenset(cal.exposure), cal.vignette is not None


def open_dataset(path: str | Path, camera_height_m: float | None = None, level: bool = False,
                 photometric: bool = True, bag=None) -> FrameSource:
    """The frame sequence at ``path``: a ROS recording (``parkingtwin.bags``, read with ``bag``: a BagOptions, or
    the defaults) or an ICPARK-layout folder."""
    from .bags import (  # rosbags is imported only for a recording
        BagDataset,
        BagOptions,
        is_bag,
    )

    if is_bag(path):
        return BagDataset(path, bag or BagOptions(), camera_height_m=camera_height_m, level=level,
                          photometric=photometric)
    if bag is not None and not Path(path).is_dir():
        raise InputError(path, "is not a ROS recording (a rosbag2 folder, .mcap, .db3 or .bag file)")
    return IcparkDataset(path, camera_height_m=camera_height_m, level=level, photometric=photometric)

"""The wire format: msgpack maps with a versioned ``schema`` field (documented in the README, "Messages").

A frame carries its pose, intrinsics, colour (JPEG or PNG, told apart by their magic bytes) and depth (uint16 in
``1 / depth_scale`` metres, losslessly compressed: Blosc-LZ4 with byte shuffle by default, PNG accepted). Decoding
checks everything a hostile or broken peer could get wrong before any pixel is decoded: types, sizes against the
limits, finite pose with a proper rotation, image headers against the declared size; a bad message raises
:class:`Rejected` with a short reason code the worker counts.

Codec choice (benchmarks/RESULTS.md, "Frame codecs"): at 1280 x 720 on the 2-core CI machine a uint16 PNG decodes
in 8.0 ms and Blosc-LZ4 in 0.82 ms; colour JPEG q90 in 8.6 ms and PNG in 39 ms.
"""

from __future__ import annotations

import io
import time
from collections.abc import Container
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import cv2
import msgpack
import numpy as np
from numcodecs import Blosc
from PIL import Image

from parkingtwin.camera import Intrinsics, intrinsics_fault
from parkingtwin.datasets import check_pose
from parkingtwin.errors import InputError
from parkingtwin.imageio import decode_rgb
from parkingtwin.tiles.glb_bytes import glb_stamp, image_mime, replace_part_images
from parkingtwin.tiles.grid import parse_tile_key

__all__ = [
    "FRAME_SCHEMA",
    "MANIFEST_SCHEMA",
    "MAX_VERSION_JUMP",
    "OCCUPANCY_SCHEMA",
    "RESEND",
    "STATUS_SCHEMA",
    "Load",
    "TILE_SCHEMA",
    "Reason",
    "FrameHeader",
    "FrameLimits",
    "FrameMessage",
    "TileHeader",
    "Rejected",
    "decode_frame",
    "decode_tile",
    "encode_frame",
    "encode_tile",
    "pack",
    "patched_update",
    "unpack",
    "update_refusal",
    "valid_name",
]

FRAME_SCHEMA = "parkingtwin.frame/1"
TILE_SCHEMA = "parkingtwin.tile/1"
STATUS_SCHEMA = "parkingtwin.status/1"
MANIFEST_SCHEMA = "parkingtwin.manifest/1"
OCCUPANCY_SCHEMA = "parkingtwin.occupancy/1"
# the attachment of a frame a robot sends again (it heard of no commit of it): a worker that has it counts it known
RESEND = b"parkingtwin.resend/1"

_BLOSC = Blosc("lz4", 5, Blosc.SHUFFLE)
_NAME_CHARS = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_.")


class Reason(StrEnum):
    """Why the service refused a message: the code it is counted under in the worker's status (``rejects``)."""

    NOT_MSGPACK = "not_msgpack"
    NOT_A_MAP = "not_a_map"
    SCHEMA = "schema"
    BAD_TYPE = "bad_type"
    MISSING_FIELD = "missing_field"
    BAD_POSE = "bad_pose"
    BAD_INTRINSICS = "bad_intrinsics"
    OVERSIZE = "oversize"
    BAD_COLOUR = "bad_colour"
    BAD_DEPTH = "bad_depth"
    SIZE_MISMATCH = "size_mismatch"
    WRONG_FLOOR = "wrong_floor"
    WRONG_MAP = "wrong_map"
    ROBOT_MISMATCH = "robot_mismatch"
    UNKNOWN_ROBOT = "unknown_robot"
    POSE_OUTSIDE_MAP = "pose_outside_map"
    DUPLICATE = "duplicate"
    NO_USABLE_PIXELS = "no_usable_pixels"
    TILE_LOCKED = "tile_locked"
    STORE_UNAVAILABLE = "store_unavailable"  # a valid frame whose tiles cannot be read: the store is gone
    INTERNAL_ERROR = "internal_error"


class Load(StrEnum):
    """The state a worker's status reports (``state``): whether it keeps up with the frames offered."""

    NORMAL = "normal"  # every queue short, every round baked as soon as frames fill it
    BEHIND = "behind"  # frames wait in a queue (more than a twentieth of one), or for the bake: the latency grows
    SHEDDING = "shedding"  # bake rounds are held back so that fusion keeps up, or a frame was dropped (10 s)


class Rejected(InputError):
    """A message the service will not take. ``reason`` is a short code (counted per reason in the status)."""

    def __init__(self, reason: Reason | str, source: str, fault: str) -> None:
        self.reason = Reason(reason)  # an unknown code is a bug here, not a new counter
        super().__init__(source, fault)


@dataclass(frozen=True)
class FrameLimits:
    max_pixels: int = 1920 * 1200
    max_bytes: int = 16 * 2**20


@dataclass
class FrameMessage:
    """A decoded frame. rgb: (H, W, 3) uint8 sRGB; depth: (H, W) float32 metres (0 invalid); T_wc: (4, 4) float64."""

    site: str
    floor: str
    robot: str
    seq: int
    stamp_ns: int
    T_wc: np.ndarray
    K: Intrinsics
    rgb: np.ndarray
    depth: np.ndarray
    map_sha256: str | None = None  # the map the frame was recorded on, where the robot knows it
    map_level: str | None = None
    # the colour's exposure in stops relative to the reference, where the camera reports it (0: the colour is at the
    # reference already); None: the worker estimates it against the twin (parkingtwin/selfcal.py)
    exposure_ev: float | None = None


def pack(obj: dict[str, Any]) -> bytes:
    """A message as msgpack bytes (bytes stay binary)."""
    return msgpack.packb(obj, use_bin_type=True)


def unpack(data: bytes, source: str, max_bytes: int = 64 * 2**20) -> dict[str, Any]:
    """A msgpack map, or :class:`Rejected` (not_msgpack, oversize, not_a_map)."""
    if len(data) > max_bytes:
        raise Rejected(Reason.OVERSIZE, source, f"message of {len(data)} bytes exceeds the limit of {max_bytes}")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True, max_str_len=4096, max_array_len=1024,
                              max_map_len=256, max_ext_len=0, max_bin_len=max_bytes)
    except Exception as exc:  # msgpack raises a family of types for truncated or garbage input
        raise Rejected(Reason.NOT_MSGPACK, source, f"not a msgpack message ({exc.__class__.__name__})") from None
    if not isinstance(obj, dict):
        raise Rejected(Reason.NOT_A_MAP, source, f"expected a msgpack map, got {type(obj).__name__}")
    return obj


def _field(obj: dict, name: str, types: type | tuple, source: str) -> Any:
    if name not in obj:
        raise Rejected(Reason.MISSING_FIELD, source, f"field {name!r} is missing")
    value = obj[name]
    types = types if isinstance(types, tuple) else (types,)
    if not isinstance(value, types) or (isinstance(value, bool) and bool not in types):
        raise Rejected(Reason.BAD_TYPE, source, f"field {name!r} has type {type(value).__name__}")
    return value


def valid_name(value: str) -> bool:
    """A robot, site or floor name: 1-64 characters of [A-Za-z0-9._-] (a zenoh key chunk)."""
    return isinstance(value, str) and 0 < len(value) <= 64 and set(value) <= _NAME_CHARS


def _name(obj: dict, name: str, source: str) -> str:
    value = _field(obj, name, str, source)
    if not valid_name(value):
        raise Rejected(Reason.BAD_TYPE, source, f"field {name!r} must be 1-64 characters of [A-Za-z0-9._-]")
    return value


@dataclass(frozen=True)
class FrameHeader:
    """Who sends a frame and on what: ``site``/``floor``, ``robot``, its ``seq``, ``stamp_ns`` (None: now),
    ``map_sha256`` and ``map_level``: the map and level the frame was recorded on (optional; a worker whose store
    holds another refuses the frame as ``wrong_map``)."""

    site: str
    floor: str
    robot: str
    seq: int
    stamp_ns: int | None = None
    map_sha256: str | None = None
    map_level: str | None = None


JPEG_QUALITY = 90  # the frames' JPEG quality (the README's codec figures are at q90)


def encode_frame(header: FrameHeader, T_wc: np.ndarray, K: Intrinsics, rgb: np.ndarray, depth_units: np.ndarray,
                 depth_scale: float = 1000.0, exposure_ev: float | None = None, colour_codec: str = "jpeg") -> bytes:
    """One frame message. T_wc: (4, 4) camera-to-world, metres; rgb: (H, W, 3) uint8 sRGB; depth_units: (H, W)
    uint16, metres = value / depth_scale. ``exposure_ev``: the colour's exposure in stops relative to the reference,
    where the camera reports it (0: at the reference already; None: left out, the worker estimates it)."""
    h = header
    if colour_codec == "jpeg":
        ok, col = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    elif colour_codec == "png":
        ok, col = cv2.imencode(".png", rgb[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 1])
    else:
        raise ValueError(f"unknown colour codec {colour_codec!r} (jpeg or png)")
    d = np.ascontiguousarray(depth_units, dtype=np.uint16)
    return pack({
        "schema": FRAME_SCHEMA, "site": h.site, "floor": h.floor, "robot": h.robot, "seq": int(h.seq),
        "stamp_ns": int(time.time_ns() if h.stamp_ns is None else h.stamp_ns),
        "T_wc": [float(x) for x in np.asarray(T_wc, np.float64).reshape(16)],
        "K": [float(K.fx), float(K.fy), float(K.cx), float(K.cy)], "width": int(K.width), "height": int(K.height),
        "colour": col.tobytes(), "depth": _BLOSC.encode(d), "depth_codec": "blosc", "depth_scale": float(depth_scale),
        **({"map_sha256": h.map_sha256} if h.map_sha256 else {}),
        **({"map_level": str(h.map_level)} if h.map_level is not None else {}),
        **({"exposure_ev": float(exposure_ev)} if exposure_ev is not None else {})})


def _map_identity(obj: dict, source: str) -> tuple[str | None, str | None]:
    """The optional ``map_sha256`` (64 hex digits) and ``map_level`` (at most 64 characters) of a frame."""
    sha = _field(obj, "map_sha256", str, source) if "map_sha256" in obj else None
    level = _field(obj, "map_level", str, source) if "map_level" in obj else None
    if sha is not None and (len(sha) != 64 or any(ch not in "0123456789abcdef" for ch in sha)):
        raise Rejected(Reason.BAD_TYPE, source, "map_sha256 must be 64 lower-case hex digits")
    if level is not None and not 0 < len(level) <= 64:
        raise Rejected(Reason.BAD_TYPE, source, "map_level must be 1-64 characters")
    return sha, level


def _image_size(data: bytes, source: str, what: str) -> tuple[int, int, str]:
    """(width, height, format) from the image header, without decoding pixels."""
    try:
        with Image.open(io.BytesIO(data)) as im:
            return im.size[0], im.size[1], im.format
    except Exception:  # PIL raises many types on garbage
        raise Rejected(Reason.BAD_COLOUR if what == "colour" else Reason.BAD_DEPTH, source,
                       f"{what} is not a readable PNG or JPEG") from None


def _pose_and_camera(obj: dict, source: str, limits: FrameLimits) -> tuple[np.ndarray, Intrinsics]:
    """``T_wc`` (4, 4) and the intrinsics of a frame message, checked."""
    T = _field(obj, "T_wc", list, source)
    Kl = _field(obj, "K", list, source)
    if len(T) != 16 or len(Kl) != 4 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in T + Kl):
        raise Rejected(Reason.BAD_TYPE, source, "T_wc must be 16 numbers and K 4 numbers (fx, fy, cx, cy)")
    try:
        T_wc = check_pose(np.asarray(T, np.float64).reshape(4, 4), f"{source} T_wc")
    except InputError as exc:
        raise Rejected(Reason.BAD_POSE, exc.source, exc.fault) from None
    W, H = _field(obj, "width", int, source), _field(obj, "height", int, source)
    if not (0 < W and 0 < H) or W * H > limits.max_pixels:
        raise Rejected(Reason.OVERSIZE, source, f"{W} x {H} pixels is outside 1..{limits.max_pixels}")
    fx, fy, cx, cy = (float(x) for x in Kl)
    fault = intrinsics_fault(fx, fy, cx, cy, W, H)
    if fault is not None:
        raise Rejected(Reason.BAD_INTRINSICS, source, f"K = {Kl} is not a pinhole camera: {fault}")
    return T_wc, Intrinsics(fx, fy, cx, cy, W, H)


def _colour(colour: bytes, W: int, H: int, source: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB from the message's JPEG or PNG bytes, checked against the message's size."""
    cw, ch, _ = _image_size(colour, source, "colour")
    if (cw, ch) != (W, H):
        raise Rejected(Reason.SIZE_MISMATCH, source, f"colour image is {cw} x {ch}, the message says {W} x {H}")
    try:
        rgb = decode_rgb(colour)
    except ValueError as exc:
        raise Rejected(Reason.BAD_COLOUR, source, f"colour image is {exc}") from None
    if rgb.shape[:2] != (H, W):  # the header said W x H: the pixels must too
        raise Rejected(Reason.BAD_COLOUR, source, f"colour image decodes to {rgb.shape[1]} x {rgb.shape[0]}")
    return rgb


def _depth(depth: bytes, codec: str, W: int, H: int, source: str) -> np.ndarray:
    """(H, W) uint16 depth units from the message's Blosc or 16-bit PNG bytes, checked."""
    if codec == "blosc":
        if len(depth) < 16:
            raise Rejected(Reason.BAD_DEPTH, source, "depth is not a Blosc buffer (shorter than its header)")
        # the Blosc header: version, lz version, flags, typesize, then nbytes, blocksize, cbytes (uint32 LE)
        nbytes, _, cbytes = np.frombuffer(depth[4:16], "<u4")
        if cbytes != len(depth):
            raise Rejected(
                Reason.BAD_DEPTH, source, f"depth buffer is {len(depth)} bytes, its Blosc header says {cbytes}"
            )
        if nbytes != W * H * 2:
            raise Rejected(
                Reason.SIZE_MISMATCH, source, f"depth holds {nbytes} bytes, {W} x {H} uint16 needs {W * H * 2}"
            )
        try:
            return np.frombuffer(_BLOSC.decode(depth), np.uint16).reshape(H, W)
        except Exception:
            raise Rejected(Reason.BAD_DEPTH, source, "depth does not decompress") from None
    if codec == "png":
        dw, dh, fmt = _image_size(depth, source, "depth")
        if (dw, dh) != (W, H) or fmt != "PNG":
            raise Rejected(
                Reason.SIZE_MISMATCH, source, f"depth PNG is {dw} x {dh} ({fmt}), the message says {W} x {H}"
            )
        d = cv2.imdecode(np.frombuffer(depth, np.uint8), cv2.IMREAD_UNCHANGED)
        if d is None or d.dtype != np.uint16 or d.shape != (H, W):
            raise Rejected(Reason.BAD_DEPTH, source, "depth PNG is not 16-bit single-channel")
        return d
    raise Rejected(Reason.BAD_DEPTH, source, f"unknown depth codec {codec[:20]!r} (blosc or png)")


def decode_frame(data: bytes, limits: FrameLimits = FrameLimits(), source: str = "frame") -> FrameMessage:
    """Validate and decode one frame message; :class:`Rejected` names the fault."""
    obj = unpack(data, source, limits.max_bytes)
    schema = _field(obj, "schema", str, source)
    if schema != FRAME_SCHEMA:
        raise Rejected(Reason.SCHEMA, source, f"unknown schema {schema[:40]!r}; this worker reads {FRAME_SCHEMA!r}")
    site, floor, robot = (_name(obj, k, source) for k in ("site", "floor", "robot"))
    seq = _field(obj, "seq", int, source)
    stamp = _field(obj, "stamp_ns", int, source)
    if not 0 <= seq < 2**62 or not 0 <= stamp < 2**63:
        raise Rejected(Reason.BAD_TYPE, source, "seq and stamp_ns must be non-negative 64-bit integers")
    source = f"{source} {robot}#{seq}"
    T_wc, K = _pose_and_camera(obj, source, limits)
    scale = _field(obj, "depth_scale", (int, float), source)
    if not (np.isfinite(scale) and scale > 0):
        raise Rejected(Reason.BAD_DEPTH, source, f"depth_scale {scale} must be a positive number")
    colour, depth = _field(obj, "colour", bytes, source), _field(obj, "depth", bytes, source)
    rgb = _colour(colour, K.width, K.height, source)
    d = _depth(depth, _field(obj, "depth_codec", str, source), K.width, K.height, source)
    return FrameMessage(site, floor, robot, seq, stamp, T_wc, K, rgb, d.astype(np.float32) / np.float32(scale),
                        *_map_identity(obj, source), _exposure(obj, source))


def _exposure(obj: dict, source: str) -> float | None:
    """The optional ``exposure_ev``: a finite number of stops within +-20 (the photometric files' range)."""
    if "exposure_ev" not in obj:
        return None
    ev = _field(obj, "exposure_ev", (int, float), source)
    if not (np.isfinite(ev) and abs(ev) <= 20):
        raise Rejected(Reason.BAD_TYPE, source, f"exposure_ev {ev!r} must be a finite number of stops within +-20")
    return float(ev)


@dataclass(frozen=True)
class TileHeader:
    """Which tile an update is of: ``site``/``floor``, the ``tile`` key, its ``version`` and ``frames`` fused,
    ``bounds`` (x0, y0, x1, y1) world metres, the ``worker`` that writes it, ``stamp_ns`` (None: now)."""

    site: str
    floor: str
    tile: str
    version: int
    frames: int
    bounds: tuple[float, float, float, float]
    worker: str = ""
    stamp_ns: int | None = None


def encode_tile(header: TileHeader, glb: bytes | None, textures: dict[str, bytes] | None = None,
                base: int = 0) -> bytes:
    """A tile update from the tile's writer; ``glb=None`` is the tile's tombstone (drop it). With ``textures`` (part
    name -> JPEG or PNG bytes), a texture-only update instead: the GLB of version ``base`` with those parts' images
    replaced (the mesh is static), and no ``glb``."""
    h = header
    msg = {"schema": TILE_SCHEMA, "site": h.site, "floor": h.floor, "tile": h.tile, "version": int(h.version),
           "frames": int(h.frames), "bounds": [float(b) for b in h.bounds], "removed": glb is None and textures is None,
           "glb": None if textures is not None else glb,
           "stamp_ns": int(time.time_ns() if h.stamp_ns is None else h.stamp_ns), "worker": h.worker}
    if textures is not None:
        msg.update(textures=textures, base=int(base))
    return pack(msg)


MAX_VERSION_JUMP = 100_000  # a tile's version moves by one per checkpoint (3 s): this is days of missed updates


def update_refusal(known: dict | None, update: dict, alive: Container[str] | None = None) -> str | None:
    """Why a watcher or a dashboard should not take a decoded tile ``update`` over the ``known`` one (its version
    and worker), or None: an older or equal version (``stale``), another worker than the one that wrote the tile
    (``foreign_worker``), or a version that jumps implausibly far (``version_jump``: a forged 999999 would hide
    every real update after it). Only the first update of a tile is taken on trust: the routers' ACL decides who
    may put tiles at all. With ``alive`` (the workers holding a liveliness token,
    :func:`service.writers.live_workers`), a tile whose writer is gone is taken from another worker as a first
    update is (a takeover: the new owner's versions do not continue the old one's)."""
    if known is None:
        return None
    if known.get("worker") and update.get("worker") != known["worker"]:
        if alive is None or known["worker"] in alive:
            return "foreign_worker"
        return None
    if not update["removed"] and update["version"] <= known.get("version", 0):
        return "stale"
    if update["version"] - known.get("version", 0) > MAX_VERSION_JUMP:
        return "version_jump"
    return None


def decode_tile(data: bytes, source: str = "tile update") -> dict[str, Any]:
    """A ``parkingtwin.tile/1`` message, checked (:class:`Rejected` names the fault)."""
    obj = unpack(data, source)
    if obj.get("schema") != TILE_SCHEMA:
        raise Rejected(
            Reason.SCHEMA, source, f"unknown schema {str(obj.get('schema'))[:40]!r}; expected {TILE_SCHEMA!r}"
        )
    _field(obj, "tile", str, source)
    version = _field(obj, "version", int, source)
    if "textures" in obj:
        _textures_fault(obj, version, source)
    elif not _field(obj, "removed", bool, source):
        glb = _field(obj, "glb", bytes, source)
        if glb[:4] != b"glTF":
            raise Rejected(Reason.BAD_TYPE, source, "glb is not a binary glTF")
    return obj


MAX_TEXTURES = 8  # parts of a tile update that carry a texture (a tile has floor, walls and ceiling)


def _textures_fault(obj: dict, version: int, source: str) -> None:
    """A texture-only update's own fields, checked: ``textures`` a map of at most MAX_TEXTURES part names to JPEG or
    PNG bytes, ``base`` a version below ``version``, ``removed`` false."""
    textures = _field(obj, "textures", dict, source)
    base = _field(obj, "base", int, source)
    if obj.get("removed") is not False or not 0 < base < version:
        raise Rejected(Reason.BAD_TYPE, source, f"a texture update of version {version} must patch a lower version "
                                                f"(base {base}) and not be a tombstone")
    if len(textures) > MAX_TEXTURES:
        raise Rejected(Reason.OVERSIZE, source, f"{len(textures)} textures (at most {MAX_TEXTURES})")
    for name, image in textures.items():
        if not isinstance(name, str) or not valid_name(name) or not isinstance(image, bytes) \
                or image_mime(image) is None:
            raise Rejected(Reason.BAD_TYPE, source, f"texture {str(name)[:40]!r} is not a part name with JPEG or "
                                                    "PNG bytes")


def patched_update(known: dict | None, update: dict) -> dict | None:
    """``update`` as a whole tile update: as it is when it carries a GLB (or is a tombstone), else the ``known``
    update's GLB with the update's textures swapped in and the GLB's stamp moved to the update's version and frames.
    None when ``known`` is not the version the texture update patches (a missed update): ask for the tile."""
    if "textures" not in update:
        return update
    if known is None or known.get("glb") is None or known.get("version") != update["base"]:
        return None
    try:
        glb = replace_part_images(known["glb"], update["textures"],
                                  glb_stamp(parse_tile_key(update["tile"]), update["version"], update["frames"]))
    except ValueError:  # a part the GLB it patches does not have: ask for the whole tile
        return None
    return {**{k: v for k, v in update.items() if k not in ("textures", "base")}, "glb": glb}

"""ROS image messages to arrays: ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8; depth 16UC1 millimetres,
32FC1 metres), ``sensor_msgs/CompressedImage`` (JPEG or PNG colour; depth as image_transport's ``compressedDepth``
PNG or its ``compressed`` plugin's 16-bit PNG), and ``sensor_msgs/CameraInfo`` to a pinhole camera with its
distortion undone."""

from __future__ import annotations

import struct
from dataclasses import dataclass

import cv2
import numpy as np

from parkingtwin.camera import Intrinsics, intrinsics_fault
from parkingtwin.imageio import decode_rgb

__all__ = ["COLOUR_ENCODINGS", "DEPTH_ENCODINGS", "MAX_CAMERA_PIXELS", "CameraModel", "ImageFault", "camera_of",
           "colour_of", "depth_of"]

COLOUR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}
_TO_RGB = {"bgr8": cv2.COLOR_BGR2RGB, "rgba8": cv2.COLOR_RGBA2RGB, "bgra8": cv2.COLOR_BGRA2RGB,
           "mono8": cv2.COLOR_GRAY2RGB}


class ImageFault(ValueError):
    """A message that does not hold a usable image; ``str()`` says what is wrong with it."""


def _rows(msg, dtype: np.dtype, channels: int) -> np.ndarray:
    """(H, W[, C]) view of an Image's data, its row ``step`` and byte order honoured."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    item = np.dtype(dtype).itemsize * channels
    data = np.asarray(msg.data, np.uint8)
    if h <= 0 or w <= 0 or step < w * item or data.size < step * (h - 1) + w * item:
        raise ImageFault(f"{msg.encoding} image {w} x {h} with step {step} holds {data.size} bytes")
    rows = np.lib.stride_tricks.as_strided(data, (h, w * item), (step, 1))
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    out = np.ascontiguousarray(rows).view(dt).reshape(h, w, channels) if channels > 1 else \
        np.ascontiguousarray(rows).view(dt).reshape(h, w)
    return out.astype(np.dtype(dtype).newbyteorder("="), copy=False)


def colour_of(msg) -> np.ndarray:
    """(H, W, 3) uint8 sRGB from an Image or CompressedImage message; :class:`ImageFault` otherwise."""
    if hasattr(msg, "format"):  # CompressedImage
        try:
            return decode_rgb(np.asarray(msg.data, np.uint8).tobytes())
        except ValueError as exc:
            raise ImageFault(f"compressed colour ({msg.format!r}) does not decode as JPEG or PNG: {exc}") from None
    enc = msg.encoding.lower()
    if enc not in _CHANNELS:
        raise ImageFault(f"colour encoding {msg.encoding!r} is not one of {', '.join(COLOUR_ENCODINGS)}")
    img = _rows(msg, np.uint8, _CHANNELS[enc])
    return img if enc == "rgb8" else cv2.cvtColor(img, _TO_RGB[enc])


def _compressed_depth(msg) -> np.ndarray:
    """image_transport's ``compressedDepth``: a 12-byte header (format, quantisation A, B) and a 16-bit PNG, raw
    millimetres for 16UC1, quantised inverse depth for 32FC1 (depth = A / (v - B), v = 0 invalid)."""
    fmt = msg.format.replace(" ", "")
    data = bytes(msg.data)
    if "rvl" in fmt.lower():
        raise ImageFault("compressedDepth RVL is not supported: record depth as compressedDepth png or raw 16UC1/32FC1")
    if len(data) < 12:
        raise ImageFault("compressedDepth message shorter than its 12-byte header")
    _, qa, qb = struct.unpack("<iff", data[:12])
    png = cv2.imdecode(np.frombuffer(data, np.uint8, offset=12), cv2.IMREAD_UNCHANGED)
    if png is None or png.dtype != np.uint16 or png.ndim != 2:
        raise ImageFault(f"compressedDepth ({msg.format!r}) does not hold a 16-bit single-channel PNG")
    if fmt.startswith("32FC1"):
        v = png.astype(np.float32)
        with np.errstate(divide="ignore"):
            d = np.where(png > 0, np.float32(qa) / (v - np.float32(qb)), 0).astype(np.float32)
        return np.where(np.isfinite(d) & (d > 0), d, 0).astype(np.float32)
    return _millimetres(png)


def _millimetres(d: np.ndarray) -> np.ndarray:
    """uint16 mm to float32 m, exactly as the ICPARK reader scales its PNGs (a bag and its folder fuse alike)."""
    return np.multiply(d, np.float32(1 / 1000), dtype=np.float32)


def _compressed_png(msg) -> np.ndarray:
    """image_transport's ``compressed`` plugin on a 16-bit depth topic (format ``"16UC1; png compressed"``): a
    plain 16-bit PNG of millimetres."""
    png = cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_UNCHANGED)
    if png is None or png.dtype != np.uint16 or png.ndim != 2:
        raise ImageFault(f"compressed depth ({msg.format!r}) does not hold a 16-bit single-channel PNG")
    return _millimetres(png)


def depth_of(msg) -> np.ndarray:
    """(H, W) float32 metres, 0 where invalid (NaN, inf, 0 or negative in the message). Compressed depth as
    image_transport writes it: its ``compressedDepth`` plugin (PNG; RVL is refused: OpenCV has no decoder for it)
    or its ``compressed`` plugin's lossless PNG of a 16UC1 image."""
    if hasattr(msg, "format"):
        fmt = msg.format.replace(" ", "").lower()
        if "compresseddepth" in fmt:
            return _compressed_depth(msg)
        if fmt.split(";")[0] in ("16uc1", "mono16") and "png" in fmt:
            return _compressed_png(msg)
        raise ImageFault(f"compressed depth format {msg.format!r} is neither image_transport's compressedDepth nor "
                         "a 16UC1 PNG (a JPEG cannot hold depth)")
    enc = msg.encoding.upper()
    if enc in ("16UC1", "MONO16"):
        return _millimetres(_rows(msg, np.uint16, 1))
    if enc == "32FC1":
        d = _rows(msg, np.float32, 1)
        return np.where(np.isfinite(d) & (d > 0), d, 0).astype(np.float32)
    raise ImageFault(f"depth encoding {msg.encoding!r} is not one of {', '.join(DEPTH_ENCODINGS)}")


MAX_CAMERA_PIXELS = 4096 * 4096  # the largest CameraInfo read (a 16 MP sensor); a bridge passes its worker's limit


@dataclass
class CameraModel:
    """A camera from its CameraInfo: the pinhole ``K`` frames are used with, and the maps that undo its distortion
    (None when there is none)."""

    K: Intrinsics
    frame_id: str
    maps: tuple[np.ndarray, np.ndarray] | None = None

    def undistort(self, img: np.ndarray, depth: bool = False) -> np.ndarray:
        """The image with the lens distortion removed (nearest neighbour for depth: no mixed edges)."""
        if self.maps is None:
            return img
        return cv2.remap(img, *self.maps, cv2.INTER_NEAREST if depth else cv2.INTER_LINEAR)


def camera_of(msg, max_pixels: int = MAX_CAMERA_PIXELS) -> CameraModel:
    """The camera of a CameraInfo message; ImageFault for a model it cannot undo (plumb_bob, rational_polynomial and
    equidistant are undone, any model with all-zero coefficients is a pinhole), or a size over ``max_pixels``
    (checked before its undistortion maps, 8 bytes a pixel, are made)."""
    k, d = (msg.k, msg.d) if hasattr(msg, "k") else (msg.K, msg.D)  # ROS 1 spells them K and D
    k = np.asarray(k, float).reshape(3, 3) if len(k) == 9 else None
    if k is None:
        raise ImageFault("CameraInfo has no 3 x 3 K")
    if not 0 < int(msg.width) * int(msg.height) <= max_pixels:
        raise ImageFault(f"CameraInfo says {int(msg.width)} x {int(msg.height)} pixels, outside 1..{max_pixels}")
    if len(d) > 16:  # the longest model ROS defines (rational_polynomial with thin prism and tilt) has 14
        raise ImageFault(f"CameraInfo has {len(d)} distortion coefficients; no camera model has more than 14")
    K = Intrinsics(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), int(msg.width), int(msg.height))
    fault = intrinsics_fault(K.fx, K.fy, K.cx, K.cy, K.width, K.height)
    if fault is not None:
        raise ImageFault(f"CameraInfo is not a pinhole camera: {fault}")
    d = np.asarray(d, float)
    model, size = msg.distortion_model, (K.width, K.height)
    if d.size == 0 or not np.any(d):
        return CameraModel(K, msg.header.frame_id)
    if not np.isfinite(d).all():
        raise ImageFault("CameraInfo distortion coefficients are not finite")
    if model in ("plumb_bob", "rational_polynomial"):
        maps = cv2.initUndistortRectifyMap(k, d, None, k, size, cv2.CV_32FC1)
    elif model == "equidistant" and d.size >= 4:
        maps = cv2.fisheye.initUndistortRectifyMap(k, d[:4], None, k, size, cv2.CV_32FC1)
    else:
        raise ImageFault(f"distortion model {model!r} ({d.size} coefficients) is not supported: record the "
                         "rectified image (image_rect) or use plumb_bob, rational_polynomial or equidistant")
    return CameraModel(K, msg.header.frame_id, maps)

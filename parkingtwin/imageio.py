"""Encoded images checked and decoded in full: a truncated JPEG decodes (libjpeg fills the rest with grey), and would
be fused as a grey frame; so does one whose data ends early though it carries its end marker, which only a decoder
that stops on libjpeg's warnings (simplejpeg's ``strict``) tells apart."""

from __future__ import annotations

import cv2
import numpy as np
import simplejpeg

__all__ = ["decode_rgb", "image_fault"]

_PNG = b"\x89PNG\r\n\x1a\n"


def image_fault(data: bytes) -> str | None:
    """Why an encoded PNG or JPEG is incomplete (it does not end with its end marker), or None.

    data: the file's bytes. Other formats are left to the decoder.
    """
    body = bytes(data[-64:]).rstrip(b"\x00")  # some writers pad
    if data[:2] == b"\xff\xd8":
        return None if body.endswith(b"\xff\xd9") else "a JPEG without its end marker (truncated)"
    if data[:8] == _PNG:
        return None if len(body) >= 8 and body[-8:-4] == b"IEND" else "a PNG without its IEND chunk (truncated)"
    return None


def decode_rgb(data: bytes) -> np.ndarray:
    """(H, W, 3) uint8 RGB of PNG or JPEG bytes, decoded in full; ValueError says why it cannot be: truncated
    (:func:`image_fault`), a JPEG libjpeg warns about (its data ends early, a corrupt segment), or not an image."""
    fault = image_fault(data)
    if fault is not None:
        raise ValueError(fault)
    if bytes(data[:2]) == b"\xff\xd8":
        try:
            return simplejpeg.decode_jpeg(bytes(data), colorspace="RGB", strict=True)
        except ValueError as exc:
            raise ValueError(f"a corrupt JPEG ({exc})") from None
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("not a readable PNG or JPEG")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)  # 1 ms where a reversed-axis copy takes 5

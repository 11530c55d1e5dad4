"""The camera datagrams ``sitl.camera`` sends: the layout and the encoders.

Little-endian, a 24-byte header ``<4sBBHIdI`` = magic, version, flags, reserved, frame id,
capture time (host monotonic s), payload length. Frames carry one JPEG; detections carry a count
and per gate its index and centre in the camera optical frame (float32 m) and a 1-sigma.
docs/datagrams.md is the reference; ``onboard.wire`` parses them, and a test checks both agree
(``sitl`` may not import ``onboard.wire``: the layout is duplicated on purpose).
"""

from __future__ import annotations

import logging
import math
import struct
from collections.abc import Sequence

import cv2
import numpy as np

log = logging.getLogger(__name__)

# --- datagram layout (keep in step with docs/datagrams.md and onboard/wire.py) ---------------
FRAME_MAGIC = b"KFRF"
DETECTION_MAGIC = b"KFRD"
WIRE_VERSION = 1
HEADER = struct.Struct("<4sBBHIdI")  # magic, version, flags, reserved, frame id, time, length
DET_COUNT = struct.Struct("<HH")  # count, reserved
DET_ITEM = struct.Struct("<BBHffff")  # gate, flags, reserved, x, y, z, sigma
DET_FLAG_SIGMA = 0x01  # the sigma field is meaningful
MAX_JPEG_BYTES = 60_000  # fits one UDP datagram with the header, with room to spare
MAX_DETECTIONS = 16


class CameraError(ValueError):
    """Bad camera options or render inputs; the message names the field."""


def encode_jpeg(image: np.ndarray, quality: int = 80, max_bytes: int = MAX_JPEG_BYTES) -> bytes:
    """JPEG bytes no larger than ``max_bytes``, lowering the quality in steps if needed."""
    q = int(quality)
    while True:
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, q])
        if not ok:
            raise CameraError("jpeg: OpenCV could not encode the image")
        if buf.size <= max_bytes:
            return buf.tobytes()
        if q <= 10:
            raise CameraError(f"jpeg: {buf.size} bytes at quality {q}, limit {max_bytes}")
        log.debug("jpeg %d bytes at quality %d, lowering", buf.size, q)
        q = max(10, q - 15)


def _header(magic: bytes, frame_id: int, capture_time_s: float, payload_len: int) -> bytes:
    if not 0 <= frame_id < 2**32:
        raise CameraError(f"frame_id: must be in [0, 2^32), got {frame_id}")
    if not math.isfinite(capture_time_s):
        raise CameraError(f"capture_time_s: must be finite, got {capture_time_s}")
    return HEADER.pack(magic, WIRE_VERSION, 0, 0, frame_id, float(capture_time_s), payload_len)


def encode_frame_datagram(frame_id: int, capture_time_s: float, jpeg_bytes: bytes) -> bytes:
    """One camera frame: header + JPEG (at most ``MAX_JPEG_BYTES``)."""
    if len(jpeg_bytes) > MAX_JPEG_BYTES:
        raise CameraError(f"jpeg_bytes: {len(jpeg_bytes)} bytes, limit {MAX_JPEG_BYTES}")
    return _header(FRAME_MAGIC, frame_id, capture_time_s, len(jpeg_bytes)) + bytes(jpeg_bytes)


def encode_detection_datagram(
    frame_id: int,
    capture_time_s: float,
    dets: Sequence[tuple[int, np.ndarray] | tuple[int, np.ndarray, float | None]],
) -> bytes:
    """Gate detections of one frame: ``(gate index, centre (3,) optical m)`` pairs, optionally
    with a 1-sigma in m as a third element."""
    if len(dets) > MAX_DETECTIONS:
        raise CameraError(f"dets: at most {MAX_DETECTIONS} detections, got {len(dets)}")
    parts = [DET_COUNT.pack(len(dets), 0)]
    for det in dets:
        gi, p = int(det[0]), np.asarray(det[1], dtype=np.float64).reshape(3)
        sigma = det[2] if len(det) > 2 else None  # type: ignore[misc]
        if not 0 <= gi < 256:
            raise CameraError(f"dets: gate index {gi} outside [0, 255]")
        flags = 0 if sigma is None else DET_FLAG_SIGMA
        parts.append(
            DET_ITEM.pack(gi, flags, 0, p[0], p[1], p[2], 0.0 if sigma is None else float(sigma))
        )
    payload = b"".join(parts)
    return _header(DETECTION_MAGIC, frame_id, capture_time_s, len(payload)) + payload

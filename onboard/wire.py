"""Parsers for the camera-frame and detection datagrams (docs/datagrams.md is the reference).

Everything that arrives on a socket is untrusted: these functions never raise anything but
:class:`WireError` (one type, with a short machine-readable ``reason``), whatever the bytes.
The daemon drops and counts a rejected datagram (RELIABILITY F6, F21).

Layout, little-endian. Header (24 bytes, ``<4sBBHIdI``): magic (``KFRF`` frame, ``KFRD``
detections), version (1), flags (0), reserved (0), frame id (uint32), capture time (float64, the
sender host's monotonic clock, s), payload length (uint32, the bytes after the header).
Frame payload: one JPEG. Detection payload: count (uint16), reserved (uint16), then per
detection (20 bytes, ``<BBHffff``): gate index, flags (bit 0: sigma valid), reserved, centre x, y,
z in the camera optical frame (float32 m), 1-sigma (float32 m).

``sitl/camera.py`` packs the same layout (it may not import this module); a test checks that the
two agree.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import cv2
import numpy as np

FRAME_MAGIC = b"KFRF"
DETECTION_MAGIC = b"KFRD"
WIRE_VERSION = 1
HEADER = struct.Struct("<4sBBHIdI")
DET_COUNT = struct.Struct("<HH")
DET_ITEM = struct.Struct("<BBHffff")
DET_FLAG_SIGMA = 0x01
MAX_DATAGRAM_BYTES = 65_507  # the largest UDP payload over IPv4
MAX_JPEG_BYTES = 60_000
MAX_DETECTIONS = 16  # = onboard.course.MAX_GATES
MAX_DISTANCE_M = 1000.0  # a gate farther than this is a corrupted number, not a gate
MAX_SIGMA_M = 1000.0
MAX_CAPTURE_TIME_S = 1e9  # monotonic clocks start near boot: ~31 years of uptime is the limit
DEFAULT_MAX_PX = 1920 * 1080

_SOF_MARKERS = frozenset(
    {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
)
_STANDALONE_MARKERS = frozenset({0x01, *range(0xD0, 0xD8)})


class WireError(ValueError):
    """A datagram was rejected; ``reason`` is a short stable tag for counting (e.g. ``magic``)."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


@dataclass(frozen=True)
class FrameMsg:
    frame_id: int
    capture_time_s: float
    jpeg: bytes


@dataclass(frozen=True)
class WireDetection:
    gate_index: int
    centre_cam_m: np.ndarray  # (3,) float64, camera optical frame (x right, y down, z forward)
    sigma_m: float | None  # 1-sigma of each coordinate, if the sender knows it


@dataclass(frozen=True)
class DetectionMsg:
    frame_id: int
    capture_time_s: float
    detections: tuple[WireDetection, ...]


def _header(data: bytes, magic: bytes) -> tuple[int, float, memoryview]:
    """Check the header; return frame id, capture time and the payload."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise WireError("type", f"expected bytes, got {type(data).__name__}")
    n = len(data)
    if n > MAX_DATAGRAM_BYTES:
        raise WireError("oversize", f"{n} bytes > {MAX_DATAGRAM_BYTES}")
    if n < HEADER.size:
        raise WireError("truncated", f"{n} bytes, header needs {HEADER.size}")
    got_magic, version, flags, reserved, frame_id, t_s, length = HEADER.unpack_from(data, 0)
    if got_magic != magic:
        raise WireError("magic", f"{got_magic!r}, expected {magic!r}")
    if version != WIRE_VERSION:
        raise WireError("version", f"{version}, expected {WIRE_VERSION}")
    if flags != 0 or reserved != 0:
        raise WireError("reserved", "header flags/reserved must be 0")
    if not math.isfinite(t_s) or not 0.0 <= t_s <= MAX_CAPTURE_TIME_S:
        raise WireError("time", f"capture time {t_s!r} not in [0, {MAX_CAPTURE_TIME_S:g}]")
    if length != n - HEADER.size:
        raise WireError("length", f"payload length {length}, datagram carries {n - HEADER.size}")
    return frame_id, t_s, memoryview(data)[HEADER.size :]


def parse_frame_datagram(data: bytes) -> FrameMsg:
    """A camera frame datagram -> :class:`FrameMsg`; raises only :class:`WireError`."""
    frame_id, t_s, payload = _header(data, FRAME_MAGIC)
    if len(payload) > MAX_JPEG_BYTES:
        raise WireError("oversize", f"jpeg {len(payload)} bytes > {MAX_JPEG_BYTES}")
    if len(payload) < 4 or payload[0] != 0xFF or payload[1] != 0xD8:
        raise WireError("jpeg", "payload is not a JPEG (no SOI marker)")
    return FrameMsg(frame_id, t_s, bytes(payload))


def parse_detection_datagram(data: bytes, n_gates: int) -> DetectionMsg:
    """A detection datagram -> :class:`DetectionMsg` for a course of ``n_gates`` gates; raises
    only :class:`WireError`."""
    frame_id, t_s, payload = _header(data, DETECTION_MAGIC)
    if len(payload) < DET_COUNT.size:
        raise WireError("truncated", "detection payload has no count")
    count, reserved = DET_COUNT.unpack_from(payload, 0)
    if reserved != 0:
        raise WireError("reserved", "detection count reserved field must be 0")
    if count > min(MAX_DETECTIONS, n_gates):
        raise WireError("count", f"{count} detections for {n_gates} gates")
    want = DET_COUNT.size + count * DET_ITEM.size
    if len(payload) != want:
        raise WireError(
            "length", f"{count} detections need {want} payload bytes, got {len(payload)}"
        )
    dets = []
    seen: set[int] = set()
    for k in range(count):
        gi, flags, res, x, y, z, sigma = DET_ITEM.unpack_from(
            payload, DET_COUNT.size + k * DET_ITEM.size
        )
        if gi >= n_gates:
            raise WireError("gate", f"gate index {gi} not in [0, {n_gates})")
        if gi in seen:
            raise WireError("gate", f"gate index {gi} twice in one datagram")
        seen.add(gi)
        if flags & ~DET_FLAG_SIGMA or res != 0:
            raise WireError("reserved", f"detection {k}: unknown flags or reserved bits")
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            raise WireError("nonfinite", f"detection {k}: centre not finite")
        if math.sqrt(x * x + y * y + z * z) > MAX_DISTANCE_M:
            raise WireError("distance", f"detection {k}: centre beyond {MAX_DISTANCE_M:g} m")
        sig: float | None = None
        if flags & DET_FLAG_SIGMA:
            if not (math.isfinite(sigma) and 0.0 < sigma <= MAX_SIGMA_M):
                raise WireError(
                    "sigma", f"detection {k}: sigma {sigma!r} not in (0, {MAX_SIGMA_M:g}]"
                )
            sig = float(sigma)
        dets.append(WireDetection(int(gi), np.array([x, y, z], dtype=np.float64), sig))
    return DetectionMsg(frame_id, t_s, tuple(dets))


def jpeg_size(data: bytes) -> tuple[int, int]:
    """(width, height) from a JPEG's SOF header, without decoding; raises :class:`WireError`."""
    n = len(data)
    if n < 4 or data[0] != 0xFF or data[1] != 0xD8:
        raise WireError("jpeg", "no SOI marker")
    i = 2
    while i + 4 <= n:  # every step advances i, so this ends within len(data) steps
        if data[i] != 0xFF:
            raise WireError("jpeg", f"expected a marker at byte {i}")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in _STANDALONE_MARKERS:
            i += 2
            continue
        (seg_len,) = struct.unpack_from(">H", data, i + 2)
        if seg_len < 2:
            raise WireError("jpeg", f"segment length {seg_len} at byte {i}")
        if marker in _SOF_MARKERS:
            if i + 9 > n:
                break
            height, width = struct.unpack_from(">HH", data, i + 5)
            if width == 0 or height == 0:
                raise WireError("jpeg", f"zero image size {width}x{height}")
            return width, height
        if marker in (0xD9, 0xDA):  # end of image, or entropy-coded data before any SOF
            break
        i += 2 + seg_len
    raise WireError("jpeg", "no frame header (SOF) found")


def decode_jpeg(data: bytes, max_px: int = DEFAULT_MAX_PX, gray: bool = True) -> np.ndarray:
    """Decode a JPEG of at most ``max_px`` pixels (width x height, checked from the header
    before any decoding so a hostile header cannot make us allocate); raises :class:`WireError`.
    Returns (H, W) uint8 if ``gray`` else (H, W, 3) BGR."""
    if len(data) > MAX_JPEG_BYTES:
        raise WireError("oversize", f"jpeg {len(data)} bytes > {MAX_JPEG_BYTES}")
    width, height = jpeg_size(data)
    if width * height > max_px:
        raise WireError("oversize", f"jpeg {width}x{height} > {max_px} px")
    try:
        img = cv2.imdecode(
            np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE if gray else cv2.IMREAD_COLOR
        )
    except cv2.error as e:
        raise WireError("jpeg", f"decoder: {e}") from None
    if img is None:
        raise WireError("jpeg", "decoder rejected the data")
    if img.shape[0] != height or img.shape[1] != width:
        raise WireError(
            "jpeg", f"decoded {img.shape[1]}x{img.shape[0]}, header said {width}x{height}"
        )
    return img

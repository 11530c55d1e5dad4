"""Bad and hostile inputs for the daemon's UDP camera port (F6, F21)."""

from __future__ import annotations

import math
import random
import socket
import struct
import time

import numpy as np

from sitl.camera import encode_detection_datagram, encode_frame_datagram

HEADER = struct.Struct("<4sBBHIdI")


def bad_detections(rng: random.Random) -> dict[str, bytes]:
    """One datagram of each kind of malformed detection datagram (F6)."""
    now = time.monotonic()
    good = encode_detection_datagram(1, now, [(0, np.array([0.0, 0.0, 8.0]))])
    return {
        "nan": encode_detection_datagram(2, now, [(0, np.array([math.nan, 0.0, 8.0]))]),
        "inf": encode_detection_datagram(3, now, [(1, np.array([0.0, math.inf, 8.0]))]),
        "far": encode_detection_datagram(4, now, [(0, np.array([0.0, 0.0, 5e3]))]),
        "bad_gate": encode_detection_datagram(5, now, [(7, np.array([0.0, 0.0, 8.0]))]),
        "bad_magic": b"XXXX" + good[4:],
        "truncated_header": good[: rng.randrange(1, HEADER.size)],
        "truncated_payload": good[: rng.randrange(HEADER.size, len(good))],
        "bad_length": good + b"\0" * 4,
        "bad_time": HEADER.pack(b"KFRD", 1, 0, 0, 1, math.nan, 4) + b"\0" * 4,
    }


#: The ``WireError.reason`` the parser must give each kind of ``bad_detections`` (F6).
BAD_DETECTION_REASON = {
    "nan": "nonfinite", "inf": "nonfinite", "far": "distance", "bad_gate": "gate",
    "bad_magic": "magic", "truncated_header": "truncated",
    "truncated_payload": "length",  # the header's payload length no longer matches
    "bad_length": "length", "bad_time": "time",
}


def outlier(now_s: float, gate: int = 0) -> bytes:
    """Well-formed, but 15 m to the side of where any gate can be: Mahalanobis-gated."""
    return encode_detection_datagram(9, now_s, [(gate, np.array([15.0, -3.0, 8.0]))])


def hostile(rng: random.Random, kind: str) -> bytes:
    """F21: garbage, huge, truncated, lying headers (frame and detection magic)."""
    now = time.monotonic()
    if kind == "garbage":
        return rng.randbytes(rng.randrange(1, 2000))
    if kind == "huge":
        return rng.randbytes(65_507)
    if kind == "huge_frame":  # a valid header around 60 kB that is no JPEG
        body = b"\xff\xd8" + rng.randbytes(59_000)
        return encode_frame_datagram(rng.randrange(1 << 32), now, body)
    if kind == "lying_length":
        return HEADER.pack(b"KFRD", 1, 0, 0, 1, now, 0xFFFFFFFF) + rng.randbytes(64)
    if kind == "max_count":
        return HEADER.pack(b"KFRD", 1, 0, 0, 1, now, 4) + struct.pack("<HH", 0xFFFF, 0)
    if kind == "truncated":
        d = encode_detection_datagram(1, now, [(0, np.array([0.0, 0.0, 8.0]))])
        return d[: rng.randrange(0, len(d))] or b"\0"
    raise ValueError(kind)


HOSTILE_KINDS = ("garbage", "huge", "huge_frame", "lying_length", "max_count", "truncated")


def sender(port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.connect(("127.0.0.1", port))
    return s

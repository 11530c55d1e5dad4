"""The datagram parsers: round trips with the mock camera's packers (the two sides of
docs/datagrams.md must agree), targeted rejections, and fuzzing that only WireError escapes."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import sitl.camera as cam
from onboard import wire
from onboard.course import load_course
from onboard.wire import (
    WireError,
    decode_jpeg,
    jpeg_size,
    parse_detection_datagram,
    parse_frame_datagram,
)

COURSE = load_course()
N_GATES = len(COURSE.gates)
FUZZ = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def jpeg() -> bytes:
    c = cam.GateCamera(COURSE)
    centres = np.array([[8.0, 0.0, -2.5], [16.0, 0.0, -2.5]])
    return c.render_jpeg(np.array([3.0, 0.0, -2.5]), 0.0, centres, np.zeros(2))


def test_both_sides_share_the_layout():
    for name in (
        "FRAME_MAGIC",
        "DETECTION_MAGIC",
        "WIRE_VERSION",
        "DET_FLAG_SIGMA",
        "MAX_JPEG_BYTES",
        "MAX_DETECTIONS",
    ):
        assert getattr(cam, name) == getattr(wire, name), name
    for name in ("HEADER", "DET_COUNT", "DET_ITEM"):
        assert getattr(cam, name).format == getattr(wire, name).format, name
    assert wire.HEADER.size == 24 and wire.DET_ITEM.size == 20


def test_frame_round_trip(jpeg):
    data = cam.encode_frame_datagram(123456, 42.125, jpeg)
    msg = parse_frame_datagram(data)
    assert (msg.frame_id, msg.capture_time_s, msg.jpeg) == (123456, 42.125, jpeg)
    img = decode_jpeg(msg.jpeg)
    assert img.shape == (COURSE.camera.height_px, COURSE.camera.width_px)
    assert jpeg_size(msg.jpeg) == (COURSE.camera.width_px, COURSE.camera.height_px)
    assert decode_jpeg(msg.jpeg, gray=False).shape == (480, 640, 3)


def test_detection_round_trip():
    rng = np.random.default_rng(0)
    dets = [(1, rng.normal(size=3) * 5), (0, np.array([0.1, -0.2, 7.5]), 0.08)]
    data = cam.encode_detection_datagram(7, 3.5, dets)
    msg = parse_detection_datagram(data, N_GATES)
    assert msg.frame_id == 7 and msg.capture_time_s == 3.5
    assert [d.gate_index for d in msg.detections] == [1, 0]
    for d, (_, p, *rest) in zip(msg.detections, dets, strict=True):
        np.testing.assert_allclose(d.centre_cam_m, p, rtol=1e-6, atol=1e-6)  # float32 on the wire
        assert d.sigma_m == (pytest.approx(rest[0]) if rest else None)
    empty = parse_detection_datagram(cam.encode_detection_datagram(8, 3.55, []), N_GATES)
    assert empty.detections == ()


def test_camera_detections_survive_the_wire():
    c = cam.GateCamera(COURSE)
    centres = np.array([[8.0, 0.2, -2.5], [16.0, -0.3, -2.4]])
    dets = c.detections(
        np.array([0.0, 0.0, -2.5]), 0.0, centres, np.random.default_rng(1), dropout=0.0
    )
    assert len(dets) == 2
    msg = parse_detection_datagram(cam.encode_detection_datagram(1, 0.5, dets), N_GATES)
    for d, (gi, p) in zip(msg.detections, dets, strict=True):
        assert d.gate_index == gi
        np.testing.assert_allclose(d.centre_cam_m, p, rtol=1e-6)


def _det_datagram(items, count=None, n_bytes_extra=b"", magic=b"KFRD", version=1, t_s=1.0):
    payload = struct.pack("<HH", len(items) if count is None else count, 0)
    payload += b"".join(struct.pack("<BBHffff", *it) for it in items) + n_bytes_extra
    return struct.pack("<4sBBHIdI", magic, version, 0, 0, 1, t_s, len(payload)) + payload


@pytest.mark.parametrize(
    ("data", "reason"),
    [
        (b"", "truncated"),
        (b"KFRD" + b"\0" * 10, "truncated"),
        (_det_datagram([], magic=b"KFRF"), "magic"),
        (_det_datagram([], version=2), "version"),
        (_det_datagram([], t_s=math.nan), "time"),
        (_det_datagram([], t_s=-1.0), "time"),
        (_det_datagram([(0, 0, 0, 1.0, 2.0, 3.0, 0.0)], count=2), "length"),
        (_det_datagram([(0, 0, 0, 1.0, 2.0, 3.0, 0.0)], n_bytes_extra=b"x"), "length"),
        (_det_datagram([(0, 0, 0, 1.0, 2.0, 3.0, 0.0)] * 3), "count"),
        (_det_datagram([], count=60000), "count"),
        (_det_datagram([(2, 0, 0, 1.0, 2.0, 3.0, 0.0)]), "gate"),
        (_det_datagram([(1, 0, 0, 1.0, 2.0, 3.0, 0.0)] * 2), "gate"),
        (_det_datagram([(0, 0, 0, math.nan, 2.0, 3.0, 0.0)]), "nonfinite"),
        (_det_datagram([(0, 0, 0, 1.0, math.inf, 3.0, 0.0)]), "nonfinite"),
        (_det_datagram([(0, 0, 0, 1.0, 2.0, 1500.0, 0.0)]), "distance"),
        (_det_datagram([(0, 1, 0, 1.0, 2.0, 3.0, -0.1)]), "sigma"),
        (_det_datagram([(0, 1, 0, 1.0, 2.0, 3.0, math.nan)]), "sigma"),
        (_det_datagram([(0, 4, 0, 1.0, 2.0, 3.0, 0.0)]), "reserved"),
        (_det_datagram([]) + b"\0" * 70_000, "oversize"),
    ],
)
def test_detection_rejections(data, reason):
    with pytest.raises(WireError) as e:
        parse_detection_datagram(data, N_GATES)
    assert e.value.reason == reason


def test_frame_rejections(jpeg):
    good = cam.encode_frame_datagram(1, 1.0, jpeg)
    with pytest.raises(WireError, match="length"):
        parse_frame_datagram(good[:-1])
    with pytest.raises(WireError, match="jpeg"):
        parse_frame_datagram(cam.HEADER.pack(b"KFRF", 1, 0, 0, 1, 1.0, 4) + b"abcd")
    big = b"\xff\xd8" + b"\0" * 61_000
    with pytest.raises(WireError, match="oversize"):
        parse_frame_datagram(cam.HEADER.pack(b"KFRF", 1, 0, 0, 1, 1.0, len(big)) + big)
    with pytest.raises(WireError, match="magic"):
        parse_frame_datagram(cam.encode_detection_datagram(1, 1.0, []))
    with pytest.raises(WireError, match="type"):
        parse_frame_datagram("not bytes")  # type: ignore[arg-type]


def test_decode_jpeg_bounds_the_size_before_decoding(jpeg):
    with pytest.raises(WireError, match="oversize"):
        decode_jpeg(jpeg, max_px=640 * 480 - 1)
    # A hostile header claiming 65535 x 65535 pixels is refused from the header alone.
    sof = jpeg.index(b"\xff\xc0")
    hostile = jpeg[: sof + 5] + struct.pack(">HH", 65535, 65535) + jpeg[sof + 9 :]
    assert jpeg_size(hostile) == (65535, 65535)
    with pytest.raises(WireError, match="oversize"):
        decode_jpeg(hostile)
    with pytest.raises(WireError, match="jpeg"):
        decode_jpeg(jpeg[:200])  # header intact, data cut: the decoder fails
    with pytest.raises(WireError, match="jpeg"):
        decode_jpeg(b"\xff\xd8\xff\xd9")


def test_camera_refuses_to_pack_bad_values():
    with pytest.raises(cam.CameraError, match="frame_id"):
        cam.encode_frame_datagram(-1, 0.0, b"\xff\xd8")
    with pytest.raises(cam.CameraError, match="jpeg_bytes"):
        cam.encode_frame_datagram(1, 0.0, b"\0" * 60_001)
    with pytest.raises(cam.CameraError, match="dets"):
        cam.encode_detection_datagram(1, 0.0, [(0, np.zeros(3))] * 17)


# --- fuzzing ---------------------------------------------------------------------------------


@FUZZ
@given(st.binary(max_size=300))
def test_fuzz_random_bytes(data):
    for parse in (
        parse_frame_datagram,
        lambda d: parse_detection_datagram(d, N_GATES),
        decode_jpeg,
        jpeg_size,
    ):
        try:
            parse(data)
        except WireError:
            pass


def _valid_detection() -> bytes:
    return cam.encode_detection_datagram(
        5, 12.5, [(0, np.array([0.2, -0.1, 6.0]), 0.1), (1, np.array([-0.3, 0.2, 14.0]))]
    )


@st.composite
def mutated(draw, base: bytes):
    data = bytearray(base)
    for _ in range(draw(st.integers(1, 6))):
        op = draw(st.sampled_from(["flip", "set", "cut", "insert"]))
        if op == "cut" and data:
            data = data[: draw(st.integers(0, len(data) - 1))]
        elif op == "insert":
            at = draw(st.integers(0, len(data)))
            data[at:at] = draw(st.binary(min_size=1, max_size=8))
        elif data:
            at = draw(st.integers(0, len(data) - 1))
            data[at] = (
                draw(st.integers(0, 255))
                if op == "set"
                else data[at] ^ (1 << draw(st.integers(0, 7)))
            )
    return bytes(data)


@FUZZ
@given(mutated(_valid_detection()))
def test_fuzz_mutated_detections(data):
    try:
        msg = parse_detection_datagram(data, N_GATES)
    except WireError:
        return
    # Whatever got through satisfies every documented rule.
    assert len(msg.detections) <= N_GATES
    for d in msg.detections:
        assert 0 <= d.gate_index < N_GATES
        assert np.all(np.isfinite(d.centre_cam_m)) and np.linalg.norm(d.centre_cam_m) <= 1000.0
        assert d.sigma_m is None or 0.0 < d.sigma_m <= 1000.0


_SMALL_JPEG = cam.encode_jpeg(np.random.default_rng(0).integers(0, 255, (24, 32), np.uint8), 60)


@FUZZ
@given(mutated(cam.encode_frame_datagram(9, 1.0, _SMALL_JPEG)))
def test_fuzz_mutated_frames(data):
    try:
        msg = parse_frame_datagram(data)
        img = decode_jpeg(msg.jpeg, max_px=64 * 64)
    except WireError:
        return
    assert img.dtype == np.uint8 and img.shape[0] * img.shape[1] <= 64 * 64

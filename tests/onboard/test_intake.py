"""Camera intake: detection datagrams in, world-frame measurements out; every datagram counted."""

from __future__ import annotations

import asyncio
import concurrent.futures
import math

import numpy as np
import pytest

from onboard.config import CameraConfig
from onboard.counters import Counters
from onboard.course import load_course
from onboard.detection import camera_to_world
from onboard.intake import Intake, LatestDatagram
from onboard.telemetry import TelemetryCache
from onboard.vehicle import Attitude, PoseSample
from onboard.wire import DET_COUNT, DET_ITEM, DETECTION_MAGIC, HEADER, WIRE_VERSION

NOW_S = 1000.0
POS_M = (0.0, 0.0, -2.5)


def _datagram(capture_s: float, dets: list[tuple[int, tuple[float, float, float]]]) -> bytes:
    payload = DET_COUNT.pack(len(dets), 0) + b"".join(
        DET_ITEM.pack(g, 0, 0, *c, 0.0) for g, c in dets)
    return HEADER.pack(DETECTION_MAGIC, WIRE_VERSION, 0, 0, 7, capture_s, len(payload)) + payload


@pytest.fixture
def intake():
    clock = lambda: NOW_S  # noqa: E731
    tm = TelemetryCache(clock)
    for k in range(10):  # the vehicle sat still for the last 0.5 s
        tm.poses.add(NOW_S - 0.5 + 0.05 * k, np.array(POS_M), np.zeros(3), 0.0)
    with concurrent.futures.ThreadPoolExecutor(1) as ex:
        yield Intake(CameraConfig(source="udp-detections"), load_course(None), None, tm,
                     Counters(), ex, clock)


def _handle(intake: Intake, data: bytes, arrival_s: float = NOW_S) -> None:
    asyncio.run(intake.handle_datagram(data, arrival_s))


def test_a_detection_becomes_a_world_measurement(intake: Intake) -> None:
    centre = (0.125, -0.25, 6.0)  # float32 on the wire: exact
    _handle(intake, _datagram(NOW_S - 0.05, [(0, centre)]))
    c = intake.counters
    assert (c.frames, c.detections, c.bad_datagrams) == (1, 1, 0)
    (z, rng), = camera_to_world([centre], intake.course.camera, POS_M, 0.0)
    m = intake.pending[0]
    assert m.gate_index == 0 and m.capture_s == NOW_S - 0.05
    assert m.z_world_m == z and m.range_m == rng
    assert intake.take() == [m] and intake.pending == {} and intake.take() == []


def test_the_newest_measurement_per_gate_is_kept(intake: Intake) -> None:
    _handle(intake, _datagram(NOW_S - 0.1, [(0, (0.0, 0.0, 6.0)), (1, (0.0, 0.0, 12.0))]))
    _handle(intake, _datagram(NOW_S - 0.05, [(0, (0.0, 0.0, 5.5))]))
    meas = {m.gate_index: m for m in intake.take()}
    assert meas[0].capture_s == NOW_S - 0.05 and meas[1].capture_s == NOW_S - 0.1


@pytest.mark.parametrize("capture_s", [NOW_S + 0.5, NOW_S - 5.0, 3.0])
def test_a_capture_stamp_not_on_our_clock_falls_back_to_arrival_minus_latency(
        intake: Intake, capture_s: float) -> None:
    _handle(intake, _datagram(capture_s, [(0, (0.0, 0.0, 6.0))]))
    assert intake.pending[0].capture_s == NOW_S - intake.course.camera.latency_s


def test_the_configured_latency_overrides_the_course(intake: Intake) -> None:
    intake.cam = CameraConfig(source="udp-detections", latency_s=0.2)
    assert intake.latency_s() == 0.2


def test_bad_datagrams_are_counted_by_reason(intake: Intake) -> None:
    _handle(intake, b"garbage")
    _handle(intake, _datagram(NOW_S, [(9, (0.0, 0.0, 6.0))]))  # no gate 10 on this course
    c = intake.counters
    assert c.bad_datagrams == 2 and sum(c.bad_by_reason.values()) == 2 and c.frames == 0
    assert intake.pending == {}


def test_no_pose_yet_means_no_measurement(intake: Intake) -> None:
    intake.telemetry = TelemetryCache(lambda: NOW_S)
    _handle(intake, _datagram(NOW_S - 0.05, [(0, (0.0, 0.0, 6.0))]))
    assert intake.counters.frames == 1 and intake.pending == {}


def test_roll_and_pitch_apply_unless_the_camera_is_stabilised(intake: Intake) -> None:
    intake.telemetry.on_attitude(Attitude(0.1, 0.05, 0.0))
    _handle(intake, _datagram(NOW_S - 0.05, [(0, (0.0, 0.0, 6.0))]))
    level = intake.take()[0].z_world_m
    intake.cam = CameraConfig(source="udp-detections", stabilised=False)
    _handle(intake, _datagram(NOW_S - 0.05, [(0, (0.0, 0.0, 6.0))]))
    tilted = intake.take()[0].z_world_m
    (z, _), = camera_to_world([(0.0, 0.0, 6.0)], intake.course.camera, POS_M, 0.0, 0.1, 0.05)
    assert tilted == z and tilted != level


def test_a_non_finite_world_point_is_counted_and_dropped(intake: Intake) -> None:
    intake.telemetry.on_position(PoseSample((math.inf, 0.0, -2.5), (0.0, 0.0, 0.0)))
    intake.telemetry.poses.add(NOW_S + 1.0, np.array([math.nan, 0.0, -2.5]), np.zeros(3), 0.0)
    intake.add_measurements(NOW_S + 1.0, [(0, np.array([0.0, 0.0, 6.0]))])
    assert intake.counters.detections_nonfinite == 1 and intake.pending == {}


def test_latest_datagram_keeps_one_and_counts_the_superseded() -> None:
    c = Counters()
    proto = LatestDatagram(lambda: 7.0, c)
    for k in range(5):
        proto.datagram_received(bytes([k]), ("127.0.0.1", 1))
    assert proto.latest == (bytes([4]), 7.0) and proto.received == 5
    assert (c.datagrams_received, c.datagrams_superseded) == (5, 4)

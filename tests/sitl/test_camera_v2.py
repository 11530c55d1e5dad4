"""The camera on a v2 course: gates at any heading and tilt, their markers in the gate's own frame,
seen from the drone's yaw; the onboard detector recovers the centre (and the gate's orientation)
from the rendered image, and a gate seen from behind shows no markers."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from onboard import gateframe
from onboard.course import load_bundled_course
from onboard.detection import GateDetector
from sitl.camera import CameraOptions, GateCamera
from sitl.camera_stream import CameraStreamer
from sitl.world import sample_gates

COURSE = load_bundled_course("slalom", v2_geometry=True)
G = len(COURSE.gates)
CENTRE = np.array([10.0, 2.0, -2.5])
FAR = np.array([1000.0, 0.0, -2.5])  # the other gates: beyond the camera's range


@pytest.fixture(scope="module")
def camera() -> GateCamera:
    return GateCamera(COURSE, CameraOptions(noise_std=2.0, seed=5))


@pytest.fixture(scope="module")
def detector() -> GateDetector:
    return GateDetector(COURSE)


def _scene(heading_deg: float, tilt_deg: float, swing_rad: float = 0.0):
    """Gate 0 at CENTRE with the given pose; the rest far away. (centres, angles, rotations)."""
    centres = np.tile(FAR, (G, 1))
    centres[0] = CENTRE
    angles = np.zeros(G)
    angles[0] = swing_rad
    rot = gateframe.rotation(np.zeros(G), np.zeros(G), np.zeros(G))
    rot[0] = gateframe.rotation(math.radians(heading_deg), math.radians(tilt_deg), swing_rad)
    return centres, angles, rot


def _vehicle_facing(range_m: float, bearing_off_deg: float, heading_deg: float,
                    tilt_deg: float) -> tuple[np.ndarray, float]:
    """A vehicle whose camera is ``range_m`` in front of gate 0, ``bearing_off_deg`` to the side of
    its normal (horizontally), yawed to look at the gate's centre."""
    n = gateframe.normal(math.radians(heading_deg + bearing_off_deg), math.radians(tilt_deg))
    cam = CENTRE - range_m * n
    d = CENTRE - cam
    yaw = math.atan2(d[1], d[0])
    mount = np.array(COURSE.camera.mount_xyz_m)
    c, s = math.cos(yaw), math.sin(yaw)
    return cam - np.array([c * mount[0] - s * mount[1], s * mount[0] + c * mount[1], mount[2]]), yaw


@pytest.mark.parametrize(("heading_deg", "tilt_deg", "off_deg", "swing_rad"), [
    (45.0, 0.0, 0.0, 0.0),
    (90.0, 0.0, 0.0, 0.0),
    (90.0, 20.0, 0.0, 0.0),
    (45.0, 20.0, 0.0, 0.0),
    (-45.0, 0.0, 25.0, 0.0),
    (90.0, 20.0, -20.0, 0.3),
])
def test_detector_recovers_the_centre_of_an_oriented_gate(camera, detector, heading_deg, tilt_deg,
                                                          off_deg, swing_rad):
    centres, angles, rot = _scene(heading_deg, tilt_deg, swing_rad)
    pos, yaw = _vehicle_facing(5.0, off_deg, heading_deg, tilt_deg)
    img = camera.render(pos, yaw, centres, angles, gate_rotations=rot)
    truth = camera.ned_to_optical(centres[0], pos, yaw)
    assert np.linalg.norm(truth) == pytest.approx(5.0, abs=1e-9)
    dets = {d.gate_index: d for d in detector.detect(img)}
    assert list(dets) == [0]
    d = dets[0]
    assert d.n_markers == 4
    assert np.linalg.norm(d.centre_cam_m - truth) < 0.05  # the detector's acceptance: 5 cm at 5 m
    # The solved gate-to-camera rotation is the gate's pose seen from the camera: the markers
    # were drawn in the gate's own (headed, tilted, swung) frame.
    R_opt_ned, _ = camera._camera_pose(pos, yaw)
    want = R_opt_ned @ rot[0]
    got, _ = cv2.Rodrigues(d.rvec)
    angle = math.degrees(math.acos(min(1.0, (np.trace(want.T @ got) - 1.0) / 2.0)))
    assert angle < 3.0


def test_the_default_rotations_are_the_courses_poses(camera):
    """Without ``gate_rotations`` the camera turns each gate by the course's heading and tilt:
    the same image as the rotations given explicitly."""
    g = COURSE.gates[0]
    centres, angles, _ = _scene(0.0, 0.0)
    rot = gateframe.rotation(np.array([x.heading_rad for x in COURSE.gates]),
                             np.array([x.tilt_rad for x in COURSE.gates]), angles)
    pos, yaw = _vehicle_facing(5.0, 0.0, g.heading_deg, g.tilt_deg)
    quiet = GateCamera(COURSE, CameraOptions(noise_std=0.0))
    a = quiet.render(pos, yaw, centres, angles)
    b = quiet.render(pos, yaw, centres, angles, gate_rotations=rot)
    assert np.array_equal(a, b) and not np.all(a == quiet.options.background)


def test_a_gate_seen_from_behind_shows_no_markers(camera, detector):
    centres, angles, rot = _scene(90.0, 0.0)
    # Behind the gate (east of it, it faces east) looking west at it: the frame, no markers.
    pos = CENTRE + np.array([0.0, 5.0, 0.0])
    img = camera.render(pos, -math.pi / 2, centres, angles, gate_rotations=rot)
    assert detector.detect(img) == []
    assert not np.all(img == camera.options.background)  # the frame is drawn, both sides
    # The pixel-free path agrees when it knows the poses; without them it sees the centre.
    rng = np.random.default_rng(0)
    assert camera.detections(pos, -math.pi / 2, centres, rng, 0.0, 0.0, 0.0,
                             gate_rotations=rot) == []
    assert [gi for gi, _ in camera.detections(pos, -math.pi / 2, centres, rng, 0.0, 0.0, 0.0)] \
        == [0]
    # From the front (west of it) it is detected on both paths.
    front = CENTRE - np.array([0.0, 5.0, 0.0])
    assert [gi for gi, _ in camera.detections(front, math.pi / 2, centres, rng, 0.0, 0.0, 0.0,
                                              gate_rotations=rot)] == [0]


def test_what_the_stream_sees_depends_on_the_vehicles_yaw():
    """The camera stream renders the mock's GateMotions (every gate at its course pose) from the
    pose it is given: facing slalom gate 0 it detects gate 0, yawed 90 degrees away it does not."""
    gates = sample_gates(COURSE, np.random.default_rng(0), 1)
    g0 = COURSE.gates[0]
    n = gateframe.normal(g0.heading_rad)
    cam = np.array(g0.pivot_m) - 6.0 * n
    pose = {"yaw": g0.heading_rad}
    streamer = CameraStreamer(COURSE, gates, 0.0, lambda: (cam, pose["yaw"]), mode="detections",
                              port=9, clock=lambda: 1.0)
    from onboard.wire import decode_jpeg, parse_detection_datagram, parse_frame_datagram

    try:
        ahead = [d.gate_index for d in parse_detection_datagram(streamer.capture(0), G).detections]
        assert ahead[0] == 0  # gate 0 straight ahead (and later gates beyond it)
        pose["yaw"] = g0.heading_rad + math.pi / 2
        away = [d.gate_index for d in parse_detection_datagram(streamer.capture(1), G).detections]
        assert 0 not in away and away != ahead
        frames = CameraStreamer(COURSE, gates, 0.0, lambda: (cam, g0.heading_rad), mode="frames",
                                port=9, clock=lambda: 1.0)
        try:
            img = decode_jpeg(parse_frame_datagram(frames.capture(0)).jpeg)
            assert next(d.gate_index for d in GateDetector(COURSE).detect(img)) == 0
        finally:
            frames.stop()
    finally:
        streamer.stop()

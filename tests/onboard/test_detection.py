"""The gate detector on frames from the synthetic camera: the acceptance test is a gate centre
recovered within 5 cm at 5 m, head-on, off-axis and swung; plus the frame helpers."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from onboard.course import load_course
from onboard.detection import DetectorOptions, GateDetector, body_to_ned, camera_to_body
from onboard.wire import decode_jpeg
from sitl.camera import CameraOptions, GateCamera

COURSE = load_course()
ROD_M = 2.5


def _gate_state(angles_rad: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Gate centres (G, 3) for the default course's pivots swung by ``angles_rad``."""
    ang = np.asarray(angles_rad, dtype=np.float64)
    pivots = np.array([g.pivot_m for g in COURSE.gates])
    rod = np.stack([np.zeros_like(ang), np.sin(ang), -np.cos(ang)], axis=1)
    return pivots + ROD_M * rod, ang


@pytest.fixture(scope="module")
def camera() -> GateCamera:
    return GateCamera(COURSE, CameraOptions(noise_std=2.0, seed=3))


@pytest.fixture(scope="module")
def detector() -> GateDetector:
    return GateDetector(COURSE)


def _check_gate0(camera, detector, pos, yaw, angles, via_jpeg=False, tol_m=0.05):
    centres, ang = _gate_state(angles)
    pos = np.asarray(pos, dtype=np.float64)
    if via_jpeg:
        img = decode_jpeg(camera.render_jpeg(pos, yaw, centres, ang))
    else:
        img = camera.render(pos, yaw, centres, ang)
    truth = camera.ned_to_optical(centres, pos, yaw)
    # The acceptance distance: gate 0 is 5 m from the camera.
    dets = {d.gate_index: d for d in detector.detect(img)}
    assert 0 in dets, "gate 0 not detected"
    d = dets[0]
    assert d.n_markers == 4
    err = float(np.linalg.norm(d.centre_cam_m - truth[0]))
    assert err < tol_m, f"centre error {err:.3f} m at range {np.linalg.norm(truth[0]):.2f} m"
    assert d.reprojection_error_px < 1.5
    return d, truth


def _pos_at_range(range_m: float, lateral_m: float = 0.0, vertical_m: float = 0.0) -> np.ndarray:
    """A vehicle position whose camera is ``range_m`` from gate 0 (unswung)."""
    centres, _ = _gate_state((0.0, 0.0))
    cam = np.array(
        [
            centres[0, 0] - math.sqrt(range_m**2 - lateral_m**2 - vertical_m**2),
            lateral_m,
            centres[0, 2] + vertical_m,
        ]
    )
    return cam - np.array(COURSE.camera.mount_xyz_m)  # yaw 0: the mount offset is along north


def test_head_on_at_5m_within_5cm(camera, detector):
    _, truth = _check_gate0(camera, detector, _pos_at_range(5.0), 0.0, (0.0, 0.0))
    assert abs(np.linalg.norm(truth[0]) - 5.0) < 1e-9


def test_head_on_through_jpeg_within_5cm(camera, detector):
    _check_gate0(camera, detector, _pos_at_range(5.0), 0.0, (0.0, 0.0), via_jpeg=True)


def test_off_axis_and_yawed_within_5cm(camera, detector):
    pos = _pos_at_range(5.0, lateral_m=1.5, vertical_m=0.8)
    # Yawed towards the gate a bit less than needed, so it sits off the image centre.
    yaw = -0.5 * math.atan2(1.5, 4.7)
    _, truth = _check_gate0(camera, detector, pos, yaw, (0.0, 0.0))
    assert abs(truth[0][0]) > 0.3  # really off-axis in the image


@pytest.mark.parametrize("angle_rad", [-0.45, 0.3])
def test_swung_gate_within_5cm(camera, detector, angle_rad):
    centres, _ = _gate_state((angle_rad, 0.0))
    pos = centres[0] - np.array([5.0, 0.0, 0.0]) - np.array(COURSE.camera.mount_xyz_m)
    d, _ = _check_gate0(camera, detector, pos, 0.0, (angle_rad, 0.0))
    # The solved rotation is the swing about the course x axis (optical z at zero yaw).
    R, _ = cv2.Rodrigues(d.rvec)
    gate_up_in_cam = R @ np.array([0.0, 0.0, -1.0])  # gate "up" (-z) in optical coordinates
    assert math.atan2(gate_up_in_cam[0], -gate_up_in_cam[1]) == pytest.approx(angle_rad, abs=0.03)


def test_approach_sweep_no_garbage_and_near_gate_found(camera, detector):
    """Flying down the course: within 6 m gate 0 is always found to 5 cm; beyond, 0.25 m markers
    are under 13 px and detections thin out, but what is reported is never far off (a lone far
    marker's ambiguous pose, metres off, must be suppressed)."""
    centres, ang = _gate_state((0.05, -0.05))
    for x_m in np.arange(-6.0, 7.6, 0.5):
        pos = np.array([x_m, 0.1, -2.4])
        img = camera.render(pos, 0.0, centres, ang)
        truth = camera.ned_to_optical(centres, pos, 0.0)
        dets = {d.gate_index: d for d in detector.detect(img)}
        for gi, d in dets.items():
            range_m = float(np.linalg.norm(truth[gi]))
            err = float(np.linalg.norm(d.centre_cam_m - truth[gi]))
            assert err < max(0.05, 0.08 * range_m), f"x={x_m}: gate {gi} {err:.2f} m off"
        if 1.5 < np.linalg.norm(truth[0]) < 6.0:
            assert 0 in dets, f"x={x_m}: gate 0 at {np.linalg.norm(truth[0]):.1f} m missed"
            assert np.linalg.norm(dets[0].centre_cam_m - truth[0]) < 0.05


def test_single_marker_gate_uses_ippe_square():
    g0 = COURSE.gates[0]
    one = dataclasses.replace(
        g0, markers=dataclasses.replace(g0.markers, ids=(0,), centres_m=((0.9, -0.9),), size_m=0.4)
    )
    course = dataclasses.replace(COURSE, gates=(one, *COURSE.gates[1:]))
    cam = GateCamera(course, CameraOptions(noise_std=1.0))
    det = GateDetector(course)
    centres, ang = _gate_state((0.15, 0.0))
    pos = centres[0] - np.array([4.5, 0.3, 0.2])
    img = cam.render(pos, 0.0, centres, ang)
    truth = cam.ned_to_optical(centres, pos, 0.0)
    d = next(d for d in det.detect(img) if d.gate_index == 0)
    assert d.n_markers == 1
    # One marker 1.3 m from the centre: its rotation error moves the centre; ~3 % of range.
    assert np.linalg.norm(d.centre_cam_m - truth[0]) < 0.15


def test_empty_and_foreign_markers_give_nothing(detector):
    blank = np.full((480, 640), 128, np.uint8)
    assert detector.detect(blank) == []
    # Marker 30 belongs to no gate of the course.
    img = blank.copy()
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    img[200:280, 280:360] = cv2.aruco.generateImageMarker(d, 30, 80)
    img = cv2.copyMakeBorder(
        img[190:290, 270:370], 190, 190, 270, 270, cv2.BORDER_CONSTANT, value=255
    )
    assert detector.detect_markers(img) == {}
    assert detector.detect(img) == []


def test_rejects_wrong_image_types(detector):
    with pytest.raises(ValueError, match="image"):
        detector.detect(np.zeros((48, 64), np.float32))


def test_detector_options_are_checked():
    with pytest.raises(ValueError, match="adaptive_win_px"):
        DetectorOptions(adaptive_win_px=8)
    with pytest.raises(ValueError, match="max_reprojection_px"):
        DetectorOptions(max_reprojection_px=float("nan"))


def test_camera_to_body_axes_and_mount():
    cam = COURSE.camera
    # Optical z (forward) is body x, optical x (right) is body y, optical y (down) is body z.
    np.testing.assert_allclose(
        camera_to_body(np.array([0.0, 0.0, 2.0]), cam), np.array([2.0, 0.0, 0.0]) + cam.mount_xyz_m
    )
    np.testing.assert_allclose(
        camera_to_body(np.array([1.0, 0.0, 0.0]), cam), np.array([0.0, 1.0, 0.0]) + cam.mount_xyz_m
    )
    np.testing.assert_allclose(
        camera_to_body(np.array([0.0, 1.0, 0.0]), cam), np.array([0.0, 0.0, 1.0]) + cam.mount_xyz_m
    )
    # A camera pitched up by 30 degrees: its optical axis points forward and up (-z in FRD).
    tilted = dataclasses.replace(cam, mount_rpy_deg=(0.0, 30.0, 0.0), mount_xyz_m=(0.0, 0.0, 0.0))
    fwd = camera_to_body(np.array([0.0, 0.0, 1.0]), tilted)
    np.testing.assert_allclose(
        fwd, [math.cos(math.radians(30)), 0.0, -math.sin(math.radians(30))], atol=1e-12
    )


def test_body_to_ned_yaw_roll_pitch():
    # Yaw 90 deg: body forward is east.
    np.testing.assert_allclose(
        body_to_ned(np.array([1.0, 0.0, 0.0]), math.pi / 2), [0, 1, 0], atol=1e-12
    )
    np.testing.assert_allclose(
        body_to_ned(np.array([1.0, 0.0, 0.0]), 0.0, vehicle_pos_m=np.array([1.0, 2.0, -3.0])),
        [2.0, 2.0, -3.0],
    )
    # Rotations preserve lengths; roll about body x leaves body x alone.
    rng = np.random.default_rng(0)
    p = rng.normal(size=(20, 3))
    q = body_to_ned(p, 0.7, roll_rad=0.2, pitch_rad=-0.3)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), np.linalg.norm(p, axis=1))
    np.testing.assert_allclose(
        body_to_ned(np.array([1.0, 0, 0]), 0.0, roll_rad=0.5), [1, 0, 0], atol=1e-12
    )


def test_helpers_agree_with_the_renderers_geometry(camera):
    """camera -> body -> NED inverts the mock camera's NED -> camera transform."""
    rng = np.random.default_rng(1)
    for _ in range(10):
        pos = rng.uniform(-5, 5, 3)
        yaw = float(rng.uniform(-math.pi, math.pi))
        pts = rng.uniform(-10, 10, (5, 3))
        opt = camera.ned_to_optical(pts, pos, yaw)
        back = body_to_ned(camera_to_body(opt, COURSE.camera), yaw, vehicle_pos_m=pos)
        np.testing.assert_allclose(back, pts, atol=1e-12)


def test_lens_distortion_is_modelled_on_both_sides():
    cam_cfg = dataclasses.replace(COURSE.camera, distortion=(-0.12, 0.03, 0.0, 0.0, 0.0))
    course = dataclasses.replace(COURSE, camera=cam_cfg)
    cam = GateCamera(course, CameraOptions(noise_std=1.0))
    centres, ang = _gate_state((0.3, 0.0))
    # Off-axis, where the distortion is largest.
    pos = centres[0] - np.array([4.0, 2.0, 1.2])
    img = cam.render(pos, 0.0, centres, ang)
    truth = cam.ned_to_optical(centres, pos, 0.0)
    assert np.hypot(truth[0][0], truth[0][1]) / truth[0][2] > 0.5
    d = next(d for d in GateDetector(course).detect(img) if d.gate_index == 0)
    assert np.linalg.norm(d.centre_cam_m - truth[0]) < 0.05
    # A detector that ignores the distortion is measurably worse on the same image.
    naive = GateDetector(COURSE).detect(img)
    naive_err = min(np.linalg.norm(n.centre_cam_m - truth[0]) for n in naive if n.gate_index == 0)
    assert naive_err > np.linalg.norm(d.centre_cam_m - truth[0])

"""The synthetic camera: what it draws, the pixel-free detections' FOV, range, noise and dropout,
and the JPEG size bound."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from onboard.course import load_course
from sitl.camera import MAX_JPEG_BYTES, CameraError, CameraOptions, GateCamera, encode_jpeg

COURSE = load_course()
CENTRES = np.array([[8.0, 0.0, -2.5], [16.0, 0.0, -2.5]])
ANGLES = np.zeros(2)
START = np.array([3.0, 0.0, -2.5])


@pytest.fixture(scope="module")
def camera() -> GateCamera:
    return GateCamera(COURSE, CameraOptions(noise_std=0.0))


def _aruco_ids(img: np.ndarray) -> list[int]:
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    _, ids, _ = det.detectMarkers(img)
    return [] if ids is None else sorted(int(i) for i in ids.reshape(-1))


def test_render_shows_the_markers_of_the_gates_ahead(camera):
    img = camera.render(START, 0.0, CENTRES, ANGLES)
    assert img.shape == (COURSE.camera.height_px, COURSE.camera.width_px, 3)
    assert img.dtype == np.uint8
    assert _aruco_ids(img) == list(range(8))


def test_markers_land_where_the_pinhole_model_puts_them(camera):
    """Each detected marker's centre is the projection of its 3D centre."""
    shifted = CENTRES + np.array([0.0, 1.0, 0.0])
    img = camera.render(START, 0.2, shifted, ANGLES)
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    corners, ids, _ = det.detectMarkers(img)
    assert ids is not None and len(ids) >= 4
    by_id = {
        int(i): c.reshape(4, 2).mean(axis=0) for c, i in zip(corners, ids.reshape(-1), strict=True)
    }
    g = COURSE.gates[0].markers
    for mid, (y, z) in zip(g.ids, g.centres_m, strict=True):
        p = camera.ned_to_optical(shifted[0] + np.array([0.0, y, z]), START, 0.2)
        uv = camera.K[:2, :2] @ (p[:2] / p[2]) + camera.K[:2, 2]
        assert np.linalg.norm(by_id[mid] - uv) < 1.0


def test_nothing_drawn_when_looking_away_or_past_the_gates(camera):
    for pos, yaw in ((START, math.pi), (np.array([20.0, 0.0, -2.5]), 0.0)):
        img = camera.render(pos, yaw, CENTRES, ANGLES)
        assert np.all(img == camera.options.background)


def test_noise_and_seed():
    a = GateCamera(COURSE, CameraOptions(noise_std=4.0, seed=1))
    b = GateCamera(COURSE, CameraOptions(noise_std=4.0, seed=1))
    ia = a.render(START, math.pi, CENTRES, ANGLES)
    assert np.array_equal(ia, b.render(START, math.pi, CENTRES, ANGLES))
    assert 3.0 < float(ia[..., 0].std()) < 5.0  # an empty scene: the std is the noise
    assert abs(float(ia.mean()) - 128.0) < 1.0


def test_jpeg_fits_a_datagram_even_when_noisy():
    noisy = GateCamera(COURSE, CameraOptions(noise_std=40.0, jpeg_quality=100))
    data = noisy.render_jpeg(START, 0.0, CENTRES, ANGLES)
    assert len(data) <= MAX_JPEG_BYTES
    assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE).shape == (480, 640)
    with pytest.raises(CameraError, match="jpeg"):
        encode_jpeg(np.random.default_rng(0).integers(0, 255, (480, 640), np.uint8), 90, 1000)


def test_blur_and_gain_change_the_image(camera):
    sharp = camera.render(START, 0.0, CENTRES, ANGLES)
    blurred = GateCamera(COURSE, CameraOptions(noise_std=0.0, blur_px=2.0)).render(
        START, 0.0, CENTRES, ANGLES
    )
    bright = GateCamera(COURSE, CameraOptions(noise_std=0.0, exposure_gain=1.5)).render(
        START, 0.0, CENTRES, ANGLES
    )
    assert (
        np.abs(cv2.Laplacian(blurred, cv2.CV_32F)).mean()
        < np.abs(cv2.Laplacian(sharp, cv2.CV_32F)).mean()
    )
    assert bright.mean() > sharp.mean() * 1.3


def test_options_and_inputs_are_checked(camera):
    with pytest.raises(CameraError, match="noise_std"):
        CameraOptions(noise_std=-1.0)
    with pytest.raises(CameraError, match="jpeg_quality"):
        CameraOptions(jpeg_quality=0)
    with pytest.raises(CameraError, match="background"):
        CameraOptions(background=300)
    with pytest.raises(CameraError, match="gate_centres_m"):
        camera.render(START, 0.0, CENTRES[:1], ANGLES[:1])
    with pytest.raises(CameraError, match="finite"):
        camera.render(START, math.nan, CENTRES, ANGLES)


# --- the pixel-free path ---------------------------------------------------------------------


def test_detections_fov_and_range(camera):
    rng = np.random.default_rng(0)
    cam = COURSE.camera
    hits = 0
    for _ in range(400):
        pos = rng.uniform([-5, -8, -8], [20, 8, 0])
        yaw = float(rng.uniform(-math.pi, math.pi))
        centres = rng.uniform([-10, -10, -10], [40, 10, 2], (2, 3))
        dets = camera.detections(pos, yaw, centres, rng, noise_m=0.0, noise_per_m=0.0, dropout=0.0)
        opt = camera.ned_to_optical(centres, pos, yaw)
        expected = [
            gi
            for gi, (x, y, z) in enumerate(opt)
            if z > 0.05
            and abs(x / z) <= cam.tan_half_fov_h
            and abs(y / z) <= cam.tan_half_fov_v
            and math.sqrt(x * x + y * y + z * z) <= cam.range_m
        ]
        assert [gi for gi, _ in dets] == expected
        for gi, p in dets:
            np.testing.assert_allclose(p, opt[gi], atol=1e-12)  # no noise asked for
        hits += len(dets)
    assert hits > 20  # the sweep did see gates


def test_detections_noise_grows_with_range_and_dropout_rate(camera):
    rng = np.random.default_rng(2)
    pos = np.array([0.0, 0.0, -2.5])
    centres = np.array([[5.0, 0.0, -2.5], [25.0, 0.0, -2.5]])
    truth = camera.ned_to_optical(centres, pos, 0.0)
    errs: dict[int, list[np.ndarray]] = {0: [], 1: []}
    n = 4000
    for _ in range(n):
        for gi, p in camera.detections(
            pos, 0.0, centres, rng, noise_m=0.03, noise_per_m=0.01, dropout=0.2
        ):
            errs[gi].append(p - truth[gi])
    for gi in (0, 1):
        e = np.array(errs[gi])
        assert abs(len(e) / n - 0.8) < 0.03  # dropout 0.2
        sigma = 0.03 + 0.01 * np.linalg.norm(truth[gi])
        assert np.allclose(e.std(axis=0), sigma, rtol=0.1)
        assert np.all(np.abs(e.mean(axis=0)) < 4 * sigma / math.sqrt(len(e)))
    # The course's own values are the defaults.
    d = camera.detections(pos, 0.0, centres, np.random.default_rng(3))
    assert all(gi in (0, 1) for gi, _ in d)


def test_detections_frame_convention(camera):
    """A gate ahead and to the east of a north-facing drone is at +x (right) in the image; one
    below it at +y (down)."""
    pos = np.array([0.0, 0.0, -2.5])
    centres = np.array([[5.0, 1.0, -2.5], [10.0, 0.0, -1.0]])
    dets = dict(camera.detections(pos, 0.0, centres, np.random.default_rng(0), 0.0, 0.0, 0.0))
    mount_x = COURSE.camera.mount_xyz_m[0]
    np.testing.assert_allclose(dets[0], [1.0, 0.0, 5.0 - mount_x], atol=1e-12)
    np.testing.assert_allclose(dets[1], [0.0, 1.5, 10.0 - mount_x], atol=1e-12)
    # Yawed 90 degrees (facing east) from 4 m west of it, gate 0 is straight ahead, and gate 1
    # (5 m to the left at 4 m depth) is outside the 90-degree field of view.
    dets = dict(
        camera.detections(
            np.array([5.0, -4.0, -2.5]),
            math.pi / 2,
            centres,
            np.random.default_rng(0),
            0.0,
            0.0,
            0.0,
        )
    )
    np.testing.assert_allclose(dets[0], [0.0, 0.0, 5.0 - mount_x], atol=1e-12)
    assert 1 not in dets

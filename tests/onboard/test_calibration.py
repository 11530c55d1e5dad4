"""Camera calibration from OpenCV's ``cv2.FileStorage`` output (issue 15 part 4).

The synthetic image: the default course's gate 0 (four ArUco markers) rendered at a known pose
through an ideal pinhole camera, then distorted with known coefficients by resampling (each
pixel of the distorted image takes the ideal image's pixel at its undistorted location). The
detector must recover the gate centre closely with the calibration and not without it.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import os
import re

import cv2
import numpy as np
import pytest

from onboard.calibration import CalibrationError, calibrated, load_calibration, parse_calibration
from onboard.config import ConfigError, load_config
from onboard.course import load_course
from onboard.detection import GateDetector
from onboard.preflight import FlightAbort, load_setup

K = np.array([[320.0, 0.0, 320.0], [0.0, 320.0, 240.0], [0.0, 0.0, 1.0]])
# Barrel distortion of a wide-angle lens (OpenCV order k1, k2, p1, p2, k3).
DIST = np.array([-0.28, 0.08, 0.001, -0.0015, -0.01])
GATE_CENTRE_CAM_M = np.array([1.2, 0.6, 4.5])  # right of and below the optical axis
GATE_YAW_RAD = np.radians(20.0)  # swung about the camera's vertical axis


def _gate_to_camera() -> np.ndarray:
    # Gate frame (x along the course, y right, z down on its face) to optical (x right, y down,
    # z forward), then the swing.
    base = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    c, s = np.cos(GATE_YAW_RAD), np.sin(GATE_YAW_RAD)
    swing = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return swing @ base


def _ideal_image(detector: GateDetector) -> np.ndarray:
    """Gate 0's markers through the undistorted pinhole K, white background."""
    img = np.full((480, 640), 255, np.uint8)
    R = _gate_to_camera()
    g = detector.course.gates[0]
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, g.markers.dictionary))
    side = 240
    for mid in g.markers.ids:
        marker = cv2.aruco.generateImageMarker(dictionary, mid, side)
        cam = detector._corners_gate[mid] @ R.T + GATE_CENTRE_CAM_M
        px = (cam @ K.T)[:, :2] / cam[:, 2:3]
        src = np.array([[0, 0], [side, 0], [side, side], [0, side]], np.float32)
        H = cv2.getPerspectiveTransform(src, px.astype(np.float32))
        warped = cv2.warpPerspective(marker, H, (640, 480), flags=cv2.INTER_AREA,
                                     borderValue=255)
        mask = cv2.warpPerspective(np.full_like(marker, 255), H, (640, 480)) > 127
        img[mask] = warped[mask]
    return img


def _distort(ideal: np.ndarray) -> np.ndarray:
    """Resample: the distorted pixel (u, v) shows the ideal image at K * undistort(u, v)."""
    h, w = ideal.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    und = cv2.undistortPoints(pts, K, DIST, P=K).reshape(h, w, 2).astype(np.float32)
    return cv2.remap(ideal, und[..., 0], und[..., 1], cv2.INTER_LINEAR, borderValue=255)


def _write_calibration(path: Path, size: tuple[int, int] = (640, 480)) -> Path:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", size[0])
    fs.write("image_height", size[1])
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", DIST.reshape(1, -1))
    fs.release()
    return path


def _centre_error_m(detector: GateDetector, image: np.ndarray) -> float:
    dets = [d for d in detector.detect(image) if d.gate_index == 0]
    assert dets, "gate 0 not detected"
    return float(np.linalg.norm(dets[0].centre_cam_m - GATE_CENTRE_CAM_M))


@pytest.mark.parametrize("ext", ["yaml", "json"])
def test_opencv_filestorage_output_loads(tmp_path, ext):
    cal = load_calibration(_write_calibration(tmp_path / f"cam.{ext}"))
    assert (cal.fx_px, cal.fy_px, cal.cx_px, cal.cy_px) == (320.0, 320.0, 320.0, 240.0)
    assert cal.distortion == tuple(DIST)
    assert cal.image_size_px == (640, 480)


def test_undistortion_with_the_calibration_recovers_the_pose_of_a_distorted_image(tmp_path):
    course = load_course(None)
    plain = GateDetector(course)
    ideal = _ideal_image(plain)
    distorted = _distort(ideal)
    assert _centre_error_m(plain, ideal) < 0.05  # the rendering itself is right

    cal = load_calibration(_write_calibration(tmp_path / "cam.yaml"))
    with_cal = GateDetector(replace(course, camera=calibrated(course.camera, cal)))
    err_with = _centre_error_m(with_cal, distorted)
    err_without = _centre_error_m(plain, distorted)
    # The uncalibrated fit still passes the detector's reprojection gate (docs/onboard.md has
    # the numbers): only the calibration tells the error.
    assert err_with < 0.03, err_with
    assert err_without > 0.2, err_without


def test_the_config_hooks_the_calibration_into_the_frame_detector(tmp_path):
    _write_calibration(tmp_path / "cam.yaml")
    (tmp_path / "flight.toml").write_text('[camera]\ncalibration = "cam.yaml"\n')
    cfg = load_config(tmp_path / "flight.toml")
    assert cfg.camera.calibration == tmp_path / "cam.yaml"  # beside the config, an input
    setup = load_setup(cfg)
    assert setup.detector is not None
    assert setup.detector.dist.tolist() == DIST.tolist()
    assert _centre_error_m(setup.detector, _distort(_ideal_image(setup.detector))) < 0.03
    # The rest of the course keeps its camera: only the detector uses the intrinsics.
    assert setup.course.camera.distortion == (0.0, 0.0, 0.0, 0.0, 0.0)


def test_a_calibration_of_another_resolution_is_refused(tmp_path):
    _write_calibration(tmp_path / "cam.yaml", size=(1280, 720))
    (tmp_path / "flight.toml").write_text('[camera]\ncalibration = "cam.yaml"\n')
    with pytest.raises(FlightAbort, match="calibrated on 1280x720 images"):
        load_setup(load_config(tmp_path / "flight.toml"))


def test_calibration_needs_an_image_source(tmp_path):
    (tmp_path / "flight.toml").write_text(
        '[camera]\nsource = "udp-detections"\ncalibration = "cam.yaml"\n')
    with pytest.raises(ConfigError, match=r"camera\.calibration"):
        load_config(tmp_path / "flight.toml")


@pytest.mark.parametrize("text, message", [
    ("garbage: [", "not a cv2.FileStorage file"),
    ("%YAML:1.0\n---\nimage_width: 640\n", "no 'camera_matrix'"),
    ("%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix\n   rows: 2\n   cols: 2\n   dt: d\n"
     "   data: [1., 0., 0., 1.]\ndistortion_coefficients: !!opencv-matrix\n   rows: 1\n"
     "   cols: 5\n   dt: d\n   data: [0., 0., 0., 0., 0.]\n", "camera_matrix must be"),
    ("%YAML:1.0\n---\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n"
     "   data: [300., 0., 320., 0., 300., 240., 0., 0., 1.]\ndistortion_coefficients: "
     "!!opencv-matrix\n   rows: 1\n   cols: 3\n   dt: d\n   data: [0., 0., 0.]\n",
     "need 4, 5 or 8"),
])
def test_broken_calibration_files_are_refused_with_the_reason(text, message):
    with pytest.raises(CalibrationError, match=message):
        parse_calibration(text, "cam.yaml")


def _board_views(directory: Path, n_views: int = 25) -> None:
    """Distorted views (K, DIST) of the docs' 7x5 ChArUco board at random poses."""
    board = cv2.aruco.CharucoBoard((7, 5), 0.030, 0.022,
                                   cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_5X5_100))
    image = board.generateImage((1400, 1000), marginSize=40)
    m_per_px = 0.21 / 1400  # the 7 x 30 mm board across the image's 1400 px
    rng = np.random.default_rng(0)
    src = np.array([[0, 0], [1400, 0], [1400, 1000], [0, 1000]], np.float32)
    directory.mkdir()
    for i in range(n_views):
        R, _ = cv2.Rodrigues(rng.uniform(-0.5, 0.5, 3))
        t = np.array([rng.uniform(-0.12, 0.0), rng.uniform(-0.09, 0.0), rng.uniform(0.2, 0.35)])
        cam = np.c_[src * m_per_px, np.zeros(4)] @ R.T + t
        px = (cam @ K.T)[:, :2] / cam[:, 2:3]
        H = cv2.getPerspectiveTransform(src, px.astype(np.float32))
        ideal = cv2.warpPerspective(image, H, (640, 480), borderValue=255)
        cv2.imwrite(str(directory / f"{i:02d}.png"), _distort(ideal))


def test_the_docs_charuco_recipe_recovers_the_lens_and_its_output_loads(tmp_path, monkeypatch):
    docs = (Path(__file__).resolve().parents[2] / "docs" / "onboard.md").read_text()
    section = docs[docs.index("### Producing one with a ChArUco board"):]
    code = re.search(r"```python\n(.*?)```", section, re.S)
    assert code is not None
    _board_views(tmp_path / "calib")
    monkeypatch.chdir(tmp_path)
    exec(compile(code.group(1), "docs/onboard.md", "exec"), {})  # the docs block, as written
    assert os.path.exists("charuco_board.png")
    cal = load_calibration(tmp_path / "camera.yaml")
    assert cal.image_size_px == (640, 480)
    assert abs(cal.fx_px / K[0, 0] - 1.0) < 0.01 and abs(cal.fy_px / K[1, 1] - 1.0) < 0.01
    assert abs(cal.distortion[0] - DIST[0]) < 0.02

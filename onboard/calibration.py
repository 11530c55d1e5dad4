"""A camera calibration as OpenCV writes it: ``[camera] calibration = "file.yaml"``.

The file is what ``cv2.FileStorage`` writes (YAML or JSON, the format told by the content):
``camera_matrix`` (3x3 ``!!opencv-matrix``) and ``distortion_coefficients`` (1xN or Nx1, N = 4,
5 or 8: OpenCV's (k1, k2, p1, p2[, k3[, k4, k5, k6]])), the names OpenCV's calibration sample and
``docs/onboard.md``'s ChArUco recipe write. ``image_width`` / ``image_height``, when present, must
match the course camera's resolution: intrinsics are in pixels of the image they were fitted on.

Quirks. OpenCV 5 writes ``%YAML 1.2`` (4.x wrote ``%YAML:1.0``); both read. A file that does not
parse makes the Python binding raise ``SystemError`` wrapping ``cv2.error``: both are caught and
reported as :class:`CalibrationError` naming the file. The file is read bounded
(``MAX_CALIBRATION_BYTES``) and parsed from memory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from onboard.course import Camera
from onboard.textio import read_bounded_text

MAX_CALIBRATION_BYTES = 64 * 1024
DISTORTION_COUNTS = (4, 5, 8)  # what the detector's solvePnP and the course schema take


class CalibrationError(ValueError):
    """A calibration file is unreadable or inconsistent; the message names the file."""


@dataclass(frozen=True)
class Calibration:
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    distortion: tuple[float, ...]
    image_size_px: tuple[int, int] | None  # (width, height) when the file says
    source: str = "<memory>"


def _matrix(fs: cv2.FileStorage, name: str, where: str) -> np.ndarray:
    node = fs.getNode(name)
    if node.isNone():
        raise CalibrationError(f"{where}: no {name!r} (cv2.FileStorage output of a calibration)")
    m = node.mat()
    if m is None:
        raise CalibrationError(f"{where}: {name} is not an opencv-matrix")
    m = np.asarray(m, dtype=np.float64)
    if not np.all(np.isfinite(m)):
        raise CalibrationError(f"{where}: {name} has a non-finite entry")
    return m


def _image_size(fs: cv2.FileStorage, where: str) -> tuple[int, int] | None:
    w, h = fs.getNode("image_width"), fs.getNode("image_height")
    if w.isNone() and h.isNone():
        return None
    if w.isNone() or h.isNone():
        raise CalibrationError(f"{where}: image_width and image_height go together")
    size = (w.real(), h.real())
    if not all(math.isfinite(v) and v.is_integer() and 16 <= v <= 8192 for v in size):
        raise CalibrationError(f"{where}: image size {size} is not a size in pixels")
    return int(size[0]), int(size[1])


def parse_calibration(text: str, source: str = "<memory>") -> Calibration:
    try:
        fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
    except (cv2.error, SystemError) as e:
        cause = e.__cause__ or e
        raise CalibrationError(f"{source}: not a cv2.FileStorage file: "
                               f"{str(cause).strip().splitlines()[-1]}") from None
    try:
        if not fs.isOpened():
            raise CalibrationError(f"{source}: not a cv2.FileStorage file (YAML or JSON)")
        k = _matrix(fs, "camera_matrix", source)
        d = _matrix(fs, "distortion_coefficients", source)
        size = _image_size(fs, source)
    finally:
        fs.release()
    if k.shape != (3, 3) or k[0, 1] != 0.0 or k[1, 0] != 0.0 or tuple(k[2]) != (0.0, 0.0, 1.0):
        raise CalibrationError(f"{source}: camera_matrix must be [[fx 0 cx] [0 fy cy] [0 0 1]], "
                               f"got {k.tolist()}")
    if not (0.0 < k[0, 0] < 1e5 and 0.0 < k[1, 1] < 1e5):
        raise CalibrationError(f"{source}: fx, fy must be positive pixels, got {k[0, 0]}, {k[1, 1]}")
    if 1 not in d.shape or d.size not in DISTORTION_COUNTS:
        raise CalibrationError(f"{source}: distortion_coefficients: need 4, 5 or 8 in one row, "
                               f"got shape {d.shape}")
    return Calibration(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]),
                       tuple(float(x) for x in d.reshape(-1)), size, source)


def load_calibration(path: str | Path) -> Calibration:
    p = Path(path)
    return parse_calibration(
        read_bounded_text(p, MAX_CALIBRATION_BYTES, "calibration file", CalibrationError), str(p))


def calibrated(camera: Camera, cal: Calibration) -> Camera:
    """The course camera with the calibration's intrinsics and distortion (mounting, field of
    view and latency stay the course's)."""
    if cal.image_size_px is not None and cal.image_size_px != (camera.width_px, camera.height_px):
        raise CalibrationError(
            f"{cal.source}: calibrated on {cal.image_size_px[0]}x{cal.image_size_px[1]} images, "
            f"the course camera is {camera.width_px}x{camera.height_px}: intrinsics are in "
            f"pixels of the calibration's images; recalibrate at the flight resolution")
    return replace(camera, fx_px=cal.fx_px, fy_px=cal.fy_px, cx_px=cal.cx_px, cy_px=cal.cy_px,
                   distortion=cal.distortion)

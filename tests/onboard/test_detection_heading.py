"""The frame detector on gates at any heading, seen from a yawed vehicle: the markers are placed
in the gate's own frame (``gateframe.marker_corners_gate``), so solvePnP's translation is the
gate's centre whatever the heading, and ``camera_to_world`` with the vehicle's yaw puts it back
in the course frame. Images are drawn here by warping each ArUco marker onto its projected
corners (the mock's renderer draws v1 gates only)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from onboard import gateframe
from onboard.course import load_bundled_course
from onboard.detection import OPTICAL_TO_MOUNT, GateDetector, camera_to_world

SLALOM = load_bundled_course("slalom", v2_geometry=True)


def _project(course, points_ned: np.ndarray, pos: np.ndarray, yaw_rad: float) -> np.ndarray:
    """NED points (..., 3) to pixels (..., 2) for the course's camera (mount rotation zero)."""
    cam = course.camera
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    R_nb = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    body = (points_ned - pos) @ R_nb - np.asarray(cam.mount_xyz_m)
    opt = body @ OPTICAL_TO_MOUNT  # optical = M^T body
    assert np.all(opt[..., 2] > 0.5), "a marker behind the camera"
    return np.stack([cam.fx_px * opt[..., 0] / opt[..., 2] + cam.cx_px,
                     cam.fy_px * opt[..., 1] / opt[..., 2] + cam.cy_px], axis=-1)


def _render(course, k: int, pos: np.ndarray, yaw_rad: float) -> np.ndarray:
    """A grey image of gate k's markers (white quiet zone around each) from pos and yaw."""
    cam, g = course.camera, course.gates[k]
    img = np.full((cam.height_px, cam.width_px), 110, np.uint8)
    R = gateframe.rotation(g.heading_rad, g.tilt_rad)
    centre = np.array(course.nominal_centre_m(k))
    size = g.markers.size_m
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, g.markers.dictionary))
    quiet = gateframe.marker_corners_gate(np.array(g.markers.centres_m), 1.6 * size)
    black = gateframe.marker_corners_gate(np.array(g.markers.centres_m), size)
    for mid, q, b in zip(g.markers.ids, quiet, black, strict=True):
        q_px = _project(course, gateframe.marker_corners_world(centre, R, q[None])[0], pos, yaw_rad)
        cv2.fillConvexPoly(img, np.round(q_px).astype(np.int32), 255)
        side = 6 * 20
        marker = cv2.aruco.generateImageMarker(dictionary, mid, side)
        src = np.float32([[0, 0], [side, 0], [side, side], [0, side]])
        dst = _project(course, gateframe.marker_corners_world(centre, R, b[None])[0], pos, yaw_rad)
        H = cv2.getPerspectiveTransform(src, dst.astype(np.float32))
        warped = cv2.warpPerspective(marker, H, (cam.width_px, cam.height_px), flags=cv2.INTER_AREA)
        mask = cv2.warpPerspective(np.full_like(marker, 255), H, (cam.width_px, cam.height_px))
        img = np.where(mask > 127, warped, img)
    return img


@pytest.mark.parametrize(("k", "pos", "yaw_deg"), [
    (0, (2.0, -3.0, -2.5), 31.0),  # heading 45, seen from its front-left, vehicle yawed ~at it
    (0, (4.5, 0.0, -2.3), 0.0),  # heading 45 from straight north of the line: 45 deg oblique
    (1, (11.0, 3.5, -2.6), -40.0),  # heading -45
    (3, (27.0, 4.0, -2.5), -35.0),
])
def test_gate_at_any_heading_gives_its_centre_from_a_yawed_vehicle(k, pos, yaw_deg) -> None:
    pos = np.array(pos)
    yaw = math.radians(yaw_deg)
    det = GateDetector(SLALOM)
    found = det.detect(_render(SLALOM, k, pos, yaw))
    assert [d.gate_index for d in found] == [k]
    assert found[0].n_markers == 4
    (z, rng), = camera_to_world([found[0].centre_cam_m], SLALOM.camera, pos, yaw)
    centre = np.array(SLALOM.nominal_centre_m(k))
    assert np.linalg.norm(np.array(z) - centre) < 0.05, (z, centre)
    assert rng == pytest.approx(np.linalg.norm(centre - pos), abs=0.05)
    # The pose's rotation is the gate's: its normal (gate x) in the world is the heading.
    R_cg, _ = cv2.Rodrigues(found[0].rvec)
    c, s = math.cos(yaw), math.sin(yaw)
    R_nb = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    normal_world = R_nb @ OPTICAL_TO_MOUNT @ R_cg[:, 0]
    want = gateframe.normal(SLALOM.gates[k].heading_rad)
    assert float(normal_world @ want) > math.cos(math.radians(3.0))

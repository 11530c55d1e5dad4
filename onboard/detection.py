"""Gate detection: ArUco markers in a camera image -> each gate's centre in the camera frame.

Frames.
- Camera optical frame (OpenCV): x right, y down, z forward, origin at the lens centre.
- Body frame (FRD): x forward, y right, z down, origin at the vehicle's reference point. The camera
  sits at ``course.camera.mount_xyz_m`` in it, rotated by ``mount_rpy_deg`` (roll, pitch, yaw,
  ZYX, mount-to-body); with zero rotation optical z = body x, optical x = body y, optical y =
  body z.
- NED course frame: x north (along the course), y east, z down.
- Gate frame (``onboard.gateframe``): origin at the gate centre, x along the gate's normal (the
  way it is flown through; north for a v1 gate), y to the flyer's right and z down in the gate's
  face. Marker ``ids[i]`` has its centre at ``centres_m[i]`` = (y, z) on that face and faces -x
  (the approaching drone); ``size_m`` is the side of the black marker square. Nothing here
  depends on the gate's heading: the pose solved is the gate's, at any heading, and
  :func:`camera_to_world` turns it into the course frame with the vehicle's yaw
  (tests/onboard/test_detection_heading.py).

The pose of a gate comes from all of its visible markers' corners at once (``cv2.solvePnP``:
SQPNP for two or more markers, IPPE_SQUARE for a single one); the gate centre is the translation
of the gate frame, whatever the gate's swing angle. No ``await`` here: the daemon calls
:meth:`GateDetector.detect` from an executor.
"""

from __future__ import annotations

import functools
import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np

from onboard.course import Camera, Course

log = logging.getLogger(__name__)

#: Optical-to-mount rotation: columns are the optical x, y, z axes in the FRD mount frame.
OPTICAL_TO_MOUNT = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True)
class DetectorOptions:
    """ArUco tuning. One adaptive-threshold window (min = max) was ~1.8x faster than OpenCV's
    default sweep of 3..23 on rendered and JPEG'd frames (shared/notes/PERFORMANCE_FACTS.md)."""

    adaptive_win_px: int = 7  # odd, >= 3
    subpixel_corners: bool = True  # corner refinement: costs ~10 %, halves the pose error
    min_marker_perimeter_rate: float = 0.02  # smallest marker perimeter / largest image side
    max_reprojection_px: float = 4.0  # a pose fitting worse than this is rejected as garbage
    # Sampling each marker bit on 8x8 pixels (OpenCV: 4) and correcting more bit errors decode
    # ~20 % more of the small (< 12 px) far markers on rendered frames.
    pixels_per_cell: int = 8
    error_correction_rate: float = 0.8
    # A lone marker's pose is ambiguous (IPPE's two solutions) and far gates' single markers gave
    # metre-sized errors: below this side length a single marker is not used.
    min_single_marker_px: float = 24.0
    # Two markers leave the gate's rotation about the line through them weakly observed: with
    # ~11 px markers (7 m) two-marker centres were 0.1-0.6 m off, three or four within 5 cm.
    min_two_marker_px: float = 16.0

    def __post_init__(self) -> None:
        if self.adaptive_win_px < 3 or self.adaptive_win_px % 2 == 0 or self.adaptive_win_px > 99:
            raise ValueError(f"adaptive_win_px: must be odd in [3, 99], got {self.adaptive_win_px}")
        if not 0.0 < self.min_marker_perimeter_rate < 1.0:
            raise ValueError(
                "min_marker_perimeter_rate: must be in (0, 1), got "
                f"{self.min_marker_perimeter_rate}"
            )
        if not 2 <= self.pixels_per_cell <= 32:
            raise ValueError(f"pixels_per_cell: must be in [2, 32], got {self.pixels_per_cell}")
        if not 0.0 <= self.error_correction_rate <= 1.0:
            raise ValueError(
                f"error_correction_rate: must be in [0, 1], got {self.error_correction_rate}"
            )
        if not (math.isfinite(self.min_single_marker_px) and self.min_single_marker_px >= 0.0):
            raise ValueError(f"min_single_marker_px: must be >= 0, got {self.min_single_marker_px}")
        if not (math.isfinite(self.max_reprojection_px) and self.max_reprojection_px > 0.0):
            raise ValueError(
                f"max_reprojection_px: must be positive, got {self.max_reprojection_px}"
            )


@dataclass(frozen=True)
class GateDetection:
    """One gate seen in one image."""

    gate_index: int
    centre_cam_m: np.ndarray  # (3,) gate centre in the camera optical frame
    n_markers: int  # markers the pose was solved from
    reprojection_error_px: float  # RMS over all corners used
    rvec: np.ndarray  # (3,) gate-to-camera rotation (Rodrigues)


class GateDetector:
    """Finds the course's markers in an image and solves each visible gate's pose."""

    def __init__(self, course: Course, options: DetectorOptions | None = None) -> None:
        self.course = course
        self.options = options or DetectorOptions()
        cam = course.camera
        self.K = np.array(
            [[cam.fx_px, 0.0, cam.cx_px], [0.0, cam.fy_px, cam.cy_px], [0.0, 0.0, 1.0]]
        )
        self.dist = np.array(cam.distortion, dtype=np.float64)
        self._gate_of_marker = course.gate_by_marker()
        # Marker id -> (4, 3) corners in the gate frame, in ArUco's TL, TR, BR, BL order as seen
        # by the approaching drone (looking +x: image right = +y, image down = +z).
        self._corners_gate: dict[int, np.ndarray] = {}
        # Marker id -> gate origin in the marker's own frame (x right, y up, z towards the
        # viewer), the frame IPPE_SQUARE solves for.
        self._origin_in_marker: dict[int, np.ndarray] = {}
        for g in course.gates:
            h = 0.5 * g.markers.size_m
            for mid, (yc, zc) in zip(g.markers.ids, g.markers.centres_m, strict=True):
                self._corners_gate[mid] = np.array(
                    [
                        [0, yc - h, zc - h],
                        [0, yc + h, zc - h],
                        [0, yc + h, zc + h],
                        [0, yc - h, zc + h],
                    ],
                    dtype=np.float64,
                )
                self._origin_in_marker[mid] = np.array([-yc, zc, 0.0])
        self._square: dict[float, np.ndarray] = {}
        # One detector per ArUco dictionary the course uses (normally exactly one).
        self._detectors = [
            cv2.aruco.ArucoDetector(
                cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)), self._params()
            )
            for name in sorted({g.markers.dictionary for g in course.gates})
        ]

    def _params(self) -> cv2.aruco.DetectorParameters:
        o = self.options
        p = cv2.aruco.DetectorParameters()
        p.adaptiveThreshWinSizeMin = o.adaptive_win_px
        p.adaptiveThreshWinSizeMax = o.adaptive_win_px
        p.adaptiveThreshWinSizeStep = 10
        p.minMarkerPerimeterRate = o.min_marker_perimeter_rate
        p.perspectiveRemovePixelPerCell = o.pixels_per_cell
        p.errorCorrectionRate = o.error_correction_rate
        if o.subpixel_corners:
            p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
            p.cornerRefinementWinSize = 3
        return p

    def _square_points(self, size_m: float) -> np.ndarray:
        """IPPE_SQUARE's required object points, in its required order."""
        pts = self._square.get(size_m)
        if pts is None:
            h = 0.5 * size_m
            pts = np.array([[-h, h, 0], [h, h, 0], [h, -h, 0], [-h, -h, 0]], dtype=np.float64)
            self._square[size_m] = pts
        return pts

    def detect_markers(self, image: np.ndarray) -> dict[int, np.ndarray]:
        """Course marker id -> its (4, 2) image corners. Ids not in the course, and ids seen more
        than once (a reflection, a second copy), are dropped."""
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        seen: dict[int, np.ndarray] = {}
        dup: set[int] = set()
        for det in self._detectors:
            corners, ids, _ = det.detectMarkers(image)
            if ids is None:
                continue
            for c, mid in zip(corners, ids.reshape(-1), strict=True):
                m = int(mid)
                if m not in self._gate_of_marker:
                    continue
                if m in seen:
                    dup.add(m)
                seen[m] = c.reshape(4, 2).astype(np.float64)
        for m in dup:
            del seen[m]
        return seen

    def detect(self, image: np.ndarray) -> list[GateDetection]:
        """Every gate whose markers are visible in ``image`` (BGR or grey, uint8), sorted by gate
        index."""
        if image.dtype != np.uint8 or image.ndim not in (2, 3):
            raise ValueError(
                f"image: expected uint8 (H, W) or (H, W, 3), got {image.dtype} {image.shape}"
            )
        markers = self.detect_markers(image)
        by_gate: dict[int, list[int]] = {}
        for mid in sorted(markers):
            by_gate.setdefault(self._gate_of_marker[mid], []).append(mid)
        out = []
        for gi in sorted(by_gate):
            det = self._solve_gate(gi, by_gate[gi], markers)
            if det is not None:
                out.append(det)
        return out

    def _solve_gate(
        self, gi: int, mids: list[int], markers: dict[int, np.ndarray]
    ) -> GateDetection | None:
        img_pts = np.concatenate([markers[m] for m in mids])
        obj_pts = np.concatenate([self._corners_gate[m] for m in mids])
        quads = img_pts.reshape(-1, 4, 2)
        side_px = float(np.linalg.norm(quads - np.roll(quads, 1, axis=1), axis=2).mean())
        if len(mids) == 1:
            mid = mids[0]
            if side_px < self.options.min_single_marker_px:
                return None
            ok, rvec, tvec = cv2.solvePnP(
                self._square_points(self.course.gates[gi].markers.size_m),
                img_pts,
                self.K,
                self.dist,
                flags=cv2.SOLVEPNP_IPPE_SQUARE,
            )
            if not ok:
                return None
            R_cm, _ = cv2.Rodrigues(rvec)
            centre = R_cm @ self._origin_in_marker[mid] + tvec.reshape(3)
            # Express the rotation as gate-to-camera like the multi-marker case: the marker frame
            # is the gate frame with axes (x, y, z)_marker = (y, -z, -x)_gate.
            R_mg = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])
            rvec_g, _ = cv2.Rodrigues(R_cm @ R_mg)
            rvec, tvec = rvec_g, centre.reshape(3, 1)
        else:
            if len(mids) == 2 and side_px < self.options.min_two_marker_px:
                return None
            ok, rvec, tvec = cv2.solvePnP(
                obj_pts, img_pts, self.K, self.dist, flags=cv2.SOLVEPNP_SQPNP
            )
            if not ok:
                return None
        proj, _ = cv2.projectPoints(obj_pts, rvec, tvec, self.K, self.dist)
        err = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img_pts) ** 2, axis=1))))
        centre = tvec.reshape(3).astype(np.float64)
        if not (np.all(np.isfinite(centre)) and math.isfinite(err)) or centre[2] <= 0.0:
            return None
        if err > self.options.max_reprojection_px:
            log.debug("gate %d: reprojection error %.2f px, rejected", gi, err)
            return None
        return GateDetection(gi, centre, len(mids), err, rvec.reshape(3).astype(np.float64))


# ---------------------------------------------------------------------------------------------
# Frame helpers


def _rpy_matrix(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Child-to-parent rotation for ZYX aerospace angles: Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def camera_to_body(p_cam_m: np.ndarray, camera: Camera | None = None) -> np.ndarray:
    """A point (..., 3) in the camera optical frame (x right, y down, z forward) to the body
    frame (FRD), for a camera mounted at ``camera.mount_xyz_m`` (body FRD) and rotated by
    ``camera.mount_rpy_deg`` (roll, pitch, yaw of the mount relative to the body). Pass the
    course's ``course.camera``; ``None`` uses the schema's default mounting."""
    cam = camera or Camera()
    r, p, y = (math.radians(a) for a in cam.mount_rpy_deg)
    R_body_opt = _rpy_matrix(r, p, y) @ OPTICAL_TO_MOUNT
    return np.asarray(p_cam_m, dtype=np.float64) @ R_body_opt.T + np.asarray(cam.mount_xyz_m)


def body_to_ned(
    p_body_m: np.ndarray,
    yaw_rad: float,
    roll_rad: float = 0.0,
    pitch_rad: float = 0.0,
    vehicle_pos_m: np.ndarray | None = None,
) -> np.ndarray:
    """A point (..., 3) in the body frame (FRD) to NED for a vehicle with attitude (roll, pitch,
    yaw) in rad (yaw 0 = north, positive towards east). Without ``vehicle_pos_m`` the result is
    the NED offset from the vehicle; with it, the NED position."""
    R = _rpy_matrix(roll_rad, pitch_rad, yaw_rad)
    out = np.asarray(p_body_m, dtype=np.float64) @ R.T
    if vehicle_pos_m is not None:
        out = out + np.asarray(vehicle_pos_m, dtype=np.float64)
    return out


def _rpy_rows(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[tuple[float, ...], ...]:
    """:func:`_rpy_matrix` as plain float rows."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return (
        (cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
        (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
        (-sp, cp * sr, cp * cr),
    )


@functools.lru_cache(maxsize=8)
def _body_from_optical(mount_rpy_deg: tuple[float, float, float]) -> tuple[tuple[float, ...], ...]:
    r, p, y = (math.radians(a) for a in mount_rpy_deg)
    m = (_rpy_matrix(r, p, y) @ OPTICAL_TO_MOUNT).tolist()
    return tuple(tuple(row) for row in m)


def camera_to_world(
    centres_cam_m: list[np.ndarray] | list[tuple[float, float, float]],
    camera: Camera,
    vehicle_pos_m: tuple[float, float, float] | list[float] | np.ndarray,
    yaw_rad: float,
    roll_rad: float = 0.0,
    pitch_rad: float = 0.0,
) -> list[tuple[tuple[float, float, float], float]]:
    """Per point in the camera optical frame: (its NED position, its range from the vehicle),
    i.e. ``z = pos + body_to_ned(camera_to_body(c, camera), yaw, roll, pitch)`` and ``|rel|``,
    in plain floats for a frame's one or two gates (the numpy helpers cost ~20 us hot and
    ~100 us on a cold cache for that; this ~4). Equal to them to round-off (~1e-15 relative;
    tested): the flight log records its output, so replay does not depend on it."""
    b = _body_from_optical(tuple(camera.mount_rpy_deg))
    mx, my, mz = (float(v) for v in camera.mount_xyz_m)
    n = _rpy_rows(roll_rad, pitch_rad, yaw_rad)
    px, py, pz = (float(v) for v in vehicle_pos_m)
    out = []
    for c in centres_cam_m:
        cx, cy, cz = float(c[0]), float(c[1]), float(c[2])
        bx = b[0][0] * cx + b[0][1] * cy + b[0][2] * cz + mx
        by = b[1][0] * cx + b[1][1] * cy + b[1][2] * cz + my
        bz = b[2][0] * cx + b[2][1] * cy + b[2][2] * cz + mz
        rx = n[0][0] * bx + n[0][1] * by + n[0][2] * bz
        ry = n[1][0] * bx + n[1][1] * by + n[1][2] * bz
        rz = n[2][0] * bx + n[2][1] * by + n[2][2] * bz
        out.append(((px + rx, py + ry, pz + rz), math.sqrt(rx * rx + ry * ry + rz * rz)))
    return out

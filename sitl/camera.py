"""The synthetic forward camera: renders the course's ArUco-marked gates, and packs datagrams.

Frames. The course frame is NED (x north along the course, y east, z down). The vehicle pose is a
position (3,) NED and a yaw (rad, 0 = north, positive towards east), with roll = pitch = 0 unless
given (``roll_rad``/``pitch_rad``: a camera fixed to the body, ``kfrl-sitl --camera-only
--camera-stabilised false``; the default level camera is a gimbal's, or the mock's). The
camera sits at ``course.camera.mount_xyz_m`` in the body frame (FRD), rotated by
``mount_rpy_deg`` (roll, pitch, yaw, ZYX order, mount-to-body). The optical frame is OpenCV's: x
right, y down, z forward; with zero mount rotation optical z = body x, optical x = body y,
optical y = body z.

Gates at any pose (course schema v2, ``onboard.gateframe``). A gate's face lies in its own y-z
plane, origin at the gate centre, x along its normal; the gate-to-course rotation is
``Rz(heading) Ry(tilt) Rx(θ)`` with the swing θ (``GateMotions.rotations``; heading = tilt = 0
is v1's ``Rx(θ)``, which maps the gate's "up" (0, 0, -1) onto the rod direction (0, sin θ, -cos θ)
of ``sitl.world``). Markers are on the front face only: they face the approaching drone (gate
-x), turn with the gate, and are not drawn (nor detected, on the pixel-free path, when the
rotations are given) from behind the gate's plane, where a real detector would see no marker.
``size_m`` is the side of the black marker square (ArUco's convention); the white quiet border
is drawn around it.

Datagrams: ``sitl.datagrams`` (layout and encoders), re-exported here where they used to live.

``sitl`` may not import ``onboard.detection`` or ``onboard.wire``: the small frame algebra here
is duplicated on purpose, and the tests compare it with the onboard helpers.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np

from onboard import gateframe
from onboard.course import Course, MarkerLayout
from sitl.datagrams import (  # noqa: F401  (the datagram side, re-exported: its old home)
    DET_COUNT,
    DET_FLAG_SIGMA,
    DET_ITEM,
    DETECTION_MAGIC,
    FRAME_MAGIC,
    HEADER,
    MAX_DETECTIONS,
    MAX_JPEG_BYTES,
    WIRE_VERSION,
    CameraError,
    encode_detection_datagram,
    encode_frame_datagram,
    encode_jpeg,
)

log = logging.getLogger(__name__)

# Nearest distance along the optical axis a marker corner may have: closer than this the
# pinhole projection explodes, and a real lens would be out of focus anyway.
_NEAR_M = 0.05
# Marker textures are cached as a mip chain (pixels per marker bit): warping a texture much larger
# than its image with bilinear sampling aliases, and a small marker then loses its bits.
_MIP_PX_PER_BIT = (1, 2, 4, 8, 16, 32)
_QUIET_BITS = 1  # white border around each marker, in marker bits


@dataclass(frozen=True)
class CameraOptions:
    """How the synthetic image is degraded, and how it is encoded."""

    noise_std: float = 2.0  # Gaussian pixel noise, 1-sigma in grey levels
    blur_px: float = 0.0  # Gaussian blur sigma in pixels (0 = sharp)
    exposure_gain: float = 1.0  # multiplies every pixel (over/under exposure)
    jpeg_quality: int = 80  # lowered automatically if a frame would not fit a datagram
    background: int = 128  # grey level of the empty scene
    frame_grey: int = 70  # grey level of the gate's frame
    seed: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.noise_std) and 0.0 <= self.noise_std <= 64.0):
            raise CameraError(f"noise_std: must be in [0, 64], got {self.noise_std}")
        if not (math.isfinite(self.blur_px) and 0.0 <= self.blur_px <= 20.0):
            raise CameraError(f"blur_px: must be in [0, 20], got {self.blur_px}")
        if not (math.isfinite(self.exposure_gain) and 0.05 <= self.exposure_gain <= 20.0):
            raise CameraError(f"exposure_gain: must be in [0.05, 20], got {self.exposure_gain}")
        if not 1 <= self.jpeg_quality <= 100:
            raise CameraError(f"jpeg_quality: must be in [1, 100], got {self.jpeg_quality}")
        for name in ("background", "frame_grey"):
            if not 0 <= getattr(self, name) <= 255:
                raise CameraError(f"{name}: must be in [0, 255], got {getattr(self, name)}")


# ---------------------------------------------------------------------------------------------
# Frame algebra


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


#: Optical-to-mount rotation: columns are the optical x (right), y (down), z (forward) axes
#: expressed in the FRD mount frame.
OPTICAL_TO_MOUNT = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def rpy_matrix(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Child-to-parent rotation for aerospace (ZYX) angles: Rz(yaw) Ry(pitch) Rx(roll)."""
    return _rot_z(yaw_rad) @ _rot_y(pitch_rad) @ _rot_x(roll_rad)


def gate_rotation(angle_rad: float) -> np.ndarray:
    """Gate-to-course rotation of a v1 gate (facing north) swung by ``angle_rad`` about the
    course x axis."""
    return _rot_x(angle_rad)


def _front_facing(origin_m: np.ndarray, centre_m: np.ndarray, R_gate: np.ndarray) -> bool:
    """Whether a camera at ``origin_m`` is in front of the gate's plane (gate x < 0), where its
    markers face it."""
    return float(np.dot(origin_m - centre_m, R_gate[:, 0])) < 0.0


class GateCamera:
    """Renders what the forward camera sees, and the pixel-free detection shortcut.

    Stateless per frame apart from the noise generator (seeded by ``options.seed``) and caches
    (marker textures, per-gate marker corners), so one instance serves a whole run.
    """

    def __init__(self, course: Course, options: CameraOptions | None = None) -> None:
        self.course = course
        self.options = options or CameraOptions()
        cam = course.camera
        self.width_px = cam.width_px
        self.height_px = cam.height_px
        self.K = np.array(
            [[cam.fx_px, 0.0, cam.cx_px], [0.0, cam.fy_px, cam.cy_px], [0.0, 0.0, 1.0]]
        )
        self.dist = np.array(cam.distortion, dtype=np.float64)
        self._no_distortion = not np.any(self.dist)
        self.mount_m = np.array(cam.mount_xyz_m, dtype=np.float64)
        r, p, y = (math.radians(a) for a in cam.mount_rpy_deg)
        # optical -> body
        self.R_body_opt = rpy_matrix(r, p, y) @ OPTICAL_TO_MOUNT
        self._rng = np.random.default_rng(self.options.seed)
        self._textures = _Textures()
        self._gate_points = [self._gate_marker_points(i) for i in range(len(course.gates))]
        self._heading_rad = np.array([g.heading_rad for g in course.gates])
        self._tilt_rad = np.array([g.tilt_rad for g in course.gates])
        self._noise_bank: np.ndarray | None = None

    # --- geometry ------------------------------------------------------------------------------

    def _gate_marker_points(self, gi: int) -> np.ndarray:
        """(M, 4, 3) corners of each marker's textured square (black marker plus quiet border)
        in the gate frame, in the texture's TL, TR, BR, BL order as seen by the approaching
        drone (looking +x: right = +y, down = +z)."""
        m = self.course.gates[gi].markers
        bits = _marker_bits(m.dictionary)
        half = 0.5 * m.size_m * (bits + 2 * _QUIET_BITS) / bits
        out = np.zeros((len(m.ids), 4, 3))
        for k, (yc, zc) in enumerate(m.centres_m):
            out[k, :, 1] = (yc - half, yc + half, yc + half, yc - half)
            out[k, :, 2] = (zc - half, zc - half, zc + half, zc + half)
        return out

    def _camera_pose(self, vehicle_pos_m: np.ndarray, vehicle_yaw_rad: float,
                     roll_rad: float = 0.0, pitch_rad: float = 0.0):
        """(R_opt_ned, camera origin in NED): p_opt = R_opt_ned @ (p_ned - origin)."""
        R_ned_body = (rpy_matrix(roll_rad, pitch_rad, float(vehicle_yaw_rad))
                      if roll_rad or pitch_rad else _rot_z(float(vehicle_yaw_rad)))
        origin = np.asarray(vehicle_pos_m, dtype=np.float64).reshape(3) + R_ned_body @ self.mount_m
        R_ned_opt = R_ned_body @ self.R_body_opt
        return R_ned_opt.T, origin

    def ned_to_optical(
        self, points_ned_m: np.ndarray, vehicle_pos_m: np.ndarray, vehicle_yaw_rad: float,
        roll_rad: float = 0.0, pitch_rad: float = 0.0,
    ) -> np.ndarray:
        """NED points (..., 3) to the camera optical frame."""
        R, origin = self._camera_pose(vehicle_pos_m, vehicle_yaw_rad, roll_rad, pitch_rad)
        return (np.asarray(points_ned_m, dtype=np.float64) - origin) @ R.T

    def _project(self, pts_opt: np.ndarray) -> np.ndarray:
        """Optical-frame points (N, 3), all in front of the camera, to pixels (N, 2)."""
        if self._no_distortion:
            # Same result as cv2.projectPoints without distortion, without its per-call overhead.
            uv = pts_opt[:, :2] / pts_opt[:, 2:3]
            return uv * (self.K[0, 0], self.K[1, 1]) + (self.K[0, 2], self.K[1, 2])
        img, _ = cv2.projectPoints(
            pts_opt.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.K, self.dist
        )
        return img.reshape(-1, 2)

    # --- rendering -----------------------------------------------------------------------------

    def _draw_frame(
        self,
        img: np.ndarray,
        gi: int,
        R_gate: np.ndarray,
        centre: np.ndarray,
        R: np.ndarray,
        origin: np.ndarray,
    ) -> None:
        """The gate's square frame (just inside the markers) for realism; clipped when close."""
        half = 0.5 * self.course.gates[gi].opening_m
        sq = np.array([[0, -half, -half], [0, half, -half], [0, half, half], [0, -half, half]])
        opt = ((sq @ R_gate.T + centre) - origin) @ R.T
        if np.any(opt[:, 2] < _NEAR_M):
            return
        px = self._project(opt)
        if not np.all(np.abs(px) < 1e5):
            return
        depth = float(opt[:, 2].mean())
        thick = max(1, min(round(0.05 * self.K[0, 0] / depth), 50))
        cv2.polylines(
            img, [np.round(px).astype(np.int32)], True, self.options.frame_grey, thick, cv2.LINE_AA
        )

    def render(
        self,
        vehicle_pos_m: np.ndarray,
        vehicle_yaw_rad: float,
        gate_centres_m: np.ndarray,
        gate_angles_rad: np.ndarray,
        grey: bool = False,
        roll_rad: float = 0.0,
        pitch_rad: float = 0.0,
        gate_rotations: np.ndarray | None = None,
    ) -> np.ndarray:
        """The camera image (H, W, 3) uint8 BGR for a vehicle at ``vehicle_pos_m`` (NED) with
        yaw ``vehicle_yaw_rad`` (roll = pitch = 0 unless given), gates at ``gate_centres_m``
        (G, 3) NED swung by ``gate_angles_rad`` (G,) in their own planes. ``gate_rotations``
        (G, 3, 3): the gates' gate-to-course rotations, swing included
        (``GateMotions.rotations``); None computes them from the course's headings and tilts
        and the angles. ``grey=True``: the (H, W) uint8 grey image the BGR one is made from (the
        scene is grey; the BGR copy is for callers that want colour images)."""
        centres = np.asarray(gate_centres_m, dtype=np.float64).reshape(-1, 3)
        angles = np.asarray(gate_angles_rad, dtype=np.float64).reshape(-1)
        if centres.shape[0] != len(self.course.gates) or angles.shape[0] != centres.shape[0]:
            raise CameraError(
                f"gate_centres_m/gate_angles_rad: need {len(self.course.gates)} gates, got "
                f"{centres.shape[0]} centres and {angles.shape[0]} angles"
            )
        rotations = self._rotations(angles, gate_rotations)
        if not (
            np.all(np.isfinite(centres))
            and np.all(np.isfinite(rotations))
            and np.all(np.isfinite(vehicle_pos_m))
            and math.isfinite(vehicle_yaw_rad)
            and math.isfinite(roll_rad)
            and math.isfinite(pitch_rad)
        ):
            raise CameraError("render: vehicle pose and gate states must be finite")
        img = np.full((self.height_px, self.width_px), self.options.background, np.uint8)
        R, origin = self._camera_pose(vehicle_pos_m, vehicle_yaw_rad, roll_rad, pitch_rad)
        # Far gates first, so a near gate covers a far one.
        order = np.argsort(-np.linalg.norm(centres - origin, axis=1))
        for gi in order:
            gate = self.course.gates[gi]
            R_gate = rotations[gi]
            self._draw_frame(img, int(gi), R_gate, centres[gi], R, origin)
            if not _front_facing(origin, centres[gi], R_gate):
                continue  # the markers' backs: nothing a detector could read
            corners = self._gate_points[gi] @ R_gate.T + centres[gi]  # (M, 4, 3) NED
            self._draw_markers(img, gate.markers, (corners - origin) @ R.T)
        img = self._degrade(img)
        return img if grey else cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)

    def _draw_markers(self, img: np.ndarray, markers: MarkerLayout, opt: np.ndarray) -> None:
        """Paint a gate's markers, their corners ``opt`` (M, 4, 3) in the optical frame."""
        range_m = self.course.camera.range_m
        for k, mid in enumerate(markers.ids):
            q = opt[k]
            # Behind, too close or beyond range: skipped whole (no partial clipping needed for
            # markers this small).
            if np.any(q[:, 2] < _NEAR_M) or np.linalg.norm(q.mean(axis=0)) > range_m:
                continue
            px = self._project(q)
            if (px[:, 0].max() < 0 or px[:, 1].max() < 0 or px[:, 0].min() >= self.width_px
                    or px[:, 1].min() >= self.height_px):
                continue
            side_px = float(np.max(np.abs(px - np.roll(px, 1, axis=0))))
            _warp_marker(img, self._textures.get(markers.dictionary, mid, side_px), px)

    def _rotations(self, angles_rad: np.ndarray, given: np.ndarray | None) -> np.ndarray:
        """(G, 3, 3) gate-to-course rotations: ``given``, or the course's poses swung by the
        angles."""
        if given is None:
            return gateframe.rotation(self._heading_rad, self._tilt_rad, angles_rad)
        rot = np.asarray(given, dtype=np.float64)
        if rot.shape != (len(self.course.gates), 3, 3):
            raise CameraError(
                f"gate_rotations: need shape ({len(self.course.gates)}, 3, 3), got {rot.shape}"
            )
        return rot

    def _degrade(self, img: np.ndarray) -> np.ndarray:
        o = self.options
        if o.exposure_gain != 1.0:
            img = cv2.convertScaleAbs(img, alpha=o.exposure_gain)
        if o.blur_px > 0.0:
            img = cv2.GaussianBlur(img, (0, 0), o.blur_px)
        if o.noise_std > 0.0:
            # Fresh Gaussian noise per frame is the render's dearest step (docs/sitl.md); a bank
            # of pre-drawn noise images, picked and shifted at random, looks the same to a
            # detector for far less.
            if self._noise_bank is None:
                self._noise_bank = np.clip(
                    np.round(self._rng.normal(0.0, o.noise_std, (4, *img.shape))), -127, 127
                ).astype(np.int16)
            k = int(self._rng.integers(len(self._noise_bank)))
            shift = int(self._rng.integers(img.shape[0]))
            noise = np.roll(self._noise_bank[k], shift, axis=0) if shift else self._noise_bank[k]
            img = cv2.add(img, noise, dtype=cv2.CV_8U)
        return img

    def render_jpeg(
        self,
        vehicle_pos_m: np.ndarray,
        vehicle_yaw_rad: float,
        gate_centres_m: np.ndarray,
        gate_angles_rad: np.ndarray,
        roll_rad: float = 0.0,
        pitch_rad: float = 0.0,
        gate_rotations: np.ndarray | None = None,
    ) -> bytes:
        """:meth:`render`, JPEG-encoded to at most ``MAX_JPEG_BYTES``."""
        # A grey scene encodes to the same picture with a third of the work.
        grey = self.render(vehicle_pos_m, vehicle_yaw_rad, gate_centres_m, gate_angles_rad, True,
                           roll_rad, pitch_rad, gate_rotations)
        return encode_jpeg(grey, self.options.jpeg_quality)

    # --- the pixel-free path --------------------------------------------------------------------

    def detections(
        self,
        vehicle_pos_m: np.ndarray,
        vehicle_yaw_rad: float,
        gate_centres_m: np.ndarray,
        rng: np.random.Generator,
        noise_m: float | None = None,
        noise_per_m: float | None = None,
        dropout: float | None = None,
        roll_rad: float = 0.0,
        pitch_rad: float = 0.0,
        gate_rotations: np.ndarray | None = None,
    ) -> list[tuple[int, np.ndarray]]:
        """Noisy gate centres in the camera optical frame (m) for every gate inside the field of
        view and range, each dropped with probability ``dropout``. The noise is isotropic with
        sigma = noise_m + noise_per_m * range. ``None`` takes the course's values.
        ``gate_rotations`` (G, 3, 3), when given, hides a gate seen from behind its plane (its
        markers face the other way), as in the rendered frames."""
        c = self.course
        noise_m = c.detection_noise_m if noise_m is None else noise_m
        noise_per_m = c.detection_noise_per_m if noise_per_m is None else noise_per_m
        dropout = c.detection_dropout if dropout is None else dropout
        opt = self.ned_to_optical(
            np.asarray(gate_centres_m, dtype=np.float64).reshape(-1, 3),
            vehicle_pos_m,
            vehicle_yaw_rad,
            roll_rad,
            pitch_rad,
        )
        centres = np.asarray(gate_centres_m, dtype=np.float64).reshape(-1, 3)
        origin = None
        if gate_rotations is not None:
            _, origin = self._camera_pose(vehicle_pos_m, vehicle_yaw_rad, roll_rad, pitch_rad)
        out: list[tuple[int, np.ndarray]] = []
        for gi, p in enumerate(opt):
            if not self.in_view(p):
                continue
            if origin is not None and not _front_facing(origin, centres[gi], gate_rotations[gi]):
                continue
            # Draw both numbers for every visible gate so the stream of random numbers does not
            # depend on which gates were dropped.
            drop = rng.random() < dropout
            sigma = noise_m + noise_per_m * float(np.linalg.norm(p))
            noisy = p + rng.normal(0.0, 1.0, 3) * sigma
            if not drop:
                out.append((gi, noisy))
        return out

    def in_view(self, p_opt_m: np.ndarray) -> bool:
        """Whether an optical-frame point is in front, inside the FOV and within range."""
        cam = self.course.camera
        x, y, z = (float(v) for v in p_opt_m)
        if z <= _NEAR_M:
            return False
        if abs(x / z) > cam.tan_half_fov_h or abs(y / z) > cam.tan_half_fov_v:
            return False
        return math.sqrt(x * x + y * y + z * z) <= cam.range_m


class _Textures:
    """Marker textures (with their quiet border) per dictionary and id, as a mip chain."""

    def __init__(self) -> None:
        self._levels: dict[tuple[str, int], list[np.ndarray]] = {}

    def get(self, dictionary: str, marker_id: int, side_px: float) -> np.ndarray:
        """The marker with its quiet border, from the mip level just larger than ``side_px``."""
        levels = self._levels.get((dictionary, marker_id))
        if levels is None:
            d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
            bits = _marker_bits(dictionary)
            top = _MIP_PX_PER_BIT[-1]
            img = cv2.aruco.generateImageMarker(d, marker_id, bits * top)
            q = _QUIET_BITS * top
            img = cv2.copyMakeBorder(img, q, q, q, q, cv2.BORDER_CONSTANT, value=255)
            n = bits + 2 * _QUIET_BITS
            levels = [
                cv2.resize(img, (n * ppb, n * ppb), interpolation=cv2.INTER_AREA)
                for ppb in _MIP_PX_PER_BIT
            ]
            self._levels[(dictionary, marker_id)] = levels
        for tex in levels:
            if tex.shape[0] >= side_px:
                return tex
        return levels[-1]


def _warp_marker(img: np.ndarray, tex: np.ndarray, dst_px: np.ndarray) -> None:
    """Paint ``tex`` onto the quad ``dst_px`` (4, 2), warping only the quad's bounding box."""
    h, w = img.shape
    x0 = max(math.floor(dst_px[:, 0].min()) - 1, 0)
    y0 = max(math.floor(dst_px[:, 1].min()) - 1, 0)
    x1 = min(math.ceil(dst_px[:, 0].max()) + 2, w)
    y1 = min(math.ceil(dst_px[:, 1].max()) + 2, h)
    if x1 <= x0 or y1 <= y0:
        return
    th, tw = tex.shape
    # Texture corners in continuous pixel coordinates (pixel centres at integers).
    src = np.array(
        [[-0.5, -0.5], [tw - 0.5, -0.5], [tw - 0.5, th - 0.5], [-0.5, th - 0.5]], np.float32
    )
    dst = (dst_px - (x0, y0)).astype(np.float32)
    H = cv2.getPerspectiveTransform(src, dst)
    roi = img[y0:y1, x0:x1].copy()
    # BORDER_TRANSPARENT leaves the background where the texture does not reach.
    cv2.warpPerspective(
        tex,
        H,
        (x1 - x0, y1 - y0),
        dst=roi,
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_TRANSPARENT,
    )
    img[y0:y1, x0:x1] = roi


def _marker_bits(dictionary: str) -> int:
    """Side of a marker in bits, black border included (DICT_4X4_* -> 6)."""
    return int(dictionary.split("_")[1].split("X")[0]) + 2

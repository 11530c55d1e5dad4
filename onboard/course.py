"""The course file: gates, their markers and motion ranges, the camera, the world box, the start box.

One schema read by the training environment, the mock's camera and the onboard detector, so the
three agree on where the gates are and what the camera sees. Frames: the NED course frame (x north
along the course, y east, z down; z = 0 is the ground).

Two schema versions (``docs/course.md``):

- v1 (no ``[course] schema`` key, or ``schema = 1``): every gate faces north and swings in the
  world's y-z plane about its pivot, like an inverted pendulum, ``c(t) = pivot + L (0, sin θ,
  -cos θ)``; gates follow each other in x.
- v2 (``schema = 2``): each gate has a pose, a ``centre_m`` (static) or a ``pivot_m`` (swinging),
  a ``heading_deg`` (yaw of its normal) and an optional ``tilt_deg``; a swinging gate swings in its
  own plane (``onboard.gateframe``). A v2 course with every gate swinging, facing north and
  untilted is a v1 course and compares equal to it.

The environment, the mock and the daemon still fly v1 geometry only, so :func:`load_course`
refuses a course that needs v2 geometry unless the caller says it handles it
(``v2_geometry=True``); :meth:`Course.v2_features` says what needs it.

Course files are untrusted input: sizes are bounded, every field is type-checked, and an error names
the field and the allowed range (``CourseError: gates[1].omega_rad_s: ...``).
"""

from __future__ import annotations

import itertools
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from onboard import course_layout, gateframe
from onboard.textio import read_bounded

MAX_COURSE_BYTES = 64 * 1024
MAX_GATES = 16
MAX_MARKERS_PER_GATE = 16
SCHEMA_VERSIONS = (1, 2)
#: Beyond this tilt a gate would be more floor than wall (and a swing in its plane no pendulum).
MAX_TILT_DEG = 60.0
_SWING_FIELDS = ("rod_length_m", "amplitude_rad", "phase_rad", "omega_rad_s")
#: OpenCV ArUco dictionaries the detector supports (names as in ``cv2.aruco``).
ARUCO_DICTIONARIES = ("DICT_4X4_50", "DICT_4X4_100", "DICT_5X5_50", "DICT_6X6_50")


class CourseError(ValueError):
    """A course file is unreadable or breaks the schema; the message names the field."""


Range = tuple[float, float]
Vec3 = tuple[float, float, float]


def _check_finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise CourseError(f"{name}: must be finite, got {value!r}")


def _check_range(name: str, rng: Range, lo: float, hi: float) -> None:
    """A [min, max] pair inside [lo, hi] with min <= max."""
    a, b = rng
    _check_finite(name, a)
    _check_finite(name, b)
    if a > b:
        raise CourseError(f"{name}: inverted range [{a}, {b}]: min must be <= max")
    if a < lo or b > hi:
        raise CourseError(f"{name}: [{a}, {b}] outside the allowed range [{lo}, {hi}]")


def _check_positive(name: str, value: float, hi: float = math.inf) -> None:
    _check_finite(name, value)
    if not 0.0 < value <= hi:
        raise CourseError(f"{name}: must be in (0, {hi}], got {value}")


@dataclass(frozen=True)
class MarkerLayout:
    """ArUco markers on a gate, in the gate's own frame (x along its normal, y to the flyer's
    right, z down in its face, origin at the gate centre; for a v1 gate x north, y east). Each
    marker's ``centres_m[i]`` is where marker ``ids[i]``'s centre sits on the gate's front face;
    markers face the approaching drone (-x) and swing with the gate."""

    dictionary: str
    ids: tuple[int, ...]
    size_m: float
    centres_m: tuple[tuple[float, float], ...]  # (y, z) in the gate plane

    def __post_init__(self) -> None:
        if self.dictionary not in ARUCO_DICTIONARIES:
            raise CourseError(
                f"markers.dictionary: {self.dictionary!r} not one of {ARUCO_DICTIONARIES}"
            )
        if not 1 <= len(self.ids) <= MAX_MARKERS_PER_GATE:
            raise CourseError(f"markers.ids: need 1..{MAX_MARKERS_PER_GATE} ids, got {len(self.ids)}")
        if len(set(self.ids)) != len(self.ids):
            raise CourseError(f"markers.ids: duplicate ids in {list(self.ids)}")
        for i in self.ids:
            if not 0 <= i < 50:
                raise CourseError(f"markers.ids: id {i} outside [0, 49]")
        _check_positive("markers.size_m", self.size_m, 2.0)
        if len(self.centres_m) != len(self.ids):
            raise CourseError(
                f"markers.centres_m: {len(self.centres_m)} centres for {len(self.ids)} ids"
            )
        for yz in self.centres_m:
            for v in yz:
                _check_finite("markers.centres_m", v)


@dataclass(frozen=True)
class Gate:
    """One gate: its pose in the course and the ranges its swing is drawn from per episode.

    A static gate (schema v2's ``centre_m``, ``swinging=False``) keeps its centre in ``pivot_m``
    with zero rod, amplitude, phase and ω ranges, so the pendulum formula gives the centre at any
    time and code written for swinging gates needs no special case.
    """

    order: int
    opening_m: float  # side of the square opening
    pivot_m: Vec3  # NED course frame: the pivot (swinging) or the centre (static)
    rod_length_m: Range
    amplitude_rad: Range
    phase_rad: Range
    omega_rad_s: Range
    markers: MarkerLayout
    heading_deg: float = 0.0  # yaw of the gate's normal (the way it is flown through), 0 = north
    tilt_deg: float = 0.0  # pitch of the normal, positive = flown through climbing
    swinging: bool = True

    @property
    def x_m(self) -> float:
        """Position along the course (v1's meaning: gates face north)."""
        return self.pivot_m[0]

    @property
    def position_field(self) -> str:
        """The file's name for ``pivot_m``: ``pivot_m`` or, for a static gate, ``centre_m``."""
        return "pivot_m" if self.swinging else "centre_m"

    @property
    def heading_rad(self) -> float:
        return math.radians(self.heading_deg)

    @property
    def tilt_rad(self) -> float:
        return math.radians(self.tilt_deg)

    @property
    def rod_mid_m(self) -> float:
        return 0.5 * (self.rod_length_m[0] + self.rod_length_m[1])

    def validate(self, where: str) -> None:
        _check_positive(f"{where}.opening_m", self.opening_m, 10.0)
        for v in self.pivot_m:
            _check_finite(f"{where}.{self.position_field}", v)
        _check_finite(f"{where}.heading_deg", self.heading_deg)
        if not -360.0 <= self.heading_deg <= 360.0:
            raise CourseError(f"{where}.heading_deg: must be in [-360, 360], got {self.heading_deg}")
        _check_finite(f"{where}.tilt_deg", self.tilt_deg)
        if not -MAX_TILT_DEG <= self.tilt_deg <= MAX_TILT_DEG:
            raise CourseError(
                f"{where}.tilt_deg: must be in [-{MAX_TILT_DEG:g}, {MAX_TILT_DEG:g}], got {self.tilt_deg}"
            )
        if not self.swinging:
            for name in _SWING_FIELDS:
                if getattr(self, name) != (0.0, 0.0):
                    raise CourseError(f"{where}.{name}: a static gate (centre_m) does not swing")
            return
        _check_range(f"{where}.rod_length_m", self.rod_length_m, 0.1, 20.0)
        _check_range(f"{where}.amplitude_rad", self.amplitude_rad, 0.0, math.pi / 2)
        _check_range(f"{where}.phase_rad", self.phase_rad, -2 * math.pi, 2 * math.pi)
        _check_range(f"{where}.omega_rad_s", self.omega_rad_s, 0.0, 10.0)

    def v2_features(self) -> list[str]:
        """What about this gate v1 geometry cannot express (empty: a v1 gate)."""
        out = []
        if not self.swinging:
            out.append("static (centre_m)")
        if self.heading_deg % 360.0 != 0.0:
            out.append(f"heading_deg = {self.heading_deg:g}")
        if self.tilt_deg != 0.0:
            out.append(f"tilt_deg = {self.tilt_deg:g}")
        return out


@dataclass(frozen=True)
class Camera:
    """Forward camera: pinhole intrinsics, mounting on the body (FRD), field of view and range."""

    width_px: int = 640
    height_px: int = 480
    fx_px: float = 320.0
    fy_px: float = 320.0
    cx_px: float = 320.0
    cy_px: float = 240.0
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    mount_xyz_m: Vec3 = (0.10, 0.0, 0.0)  # camera origin in the body frame (FRD)
    mount_rpy_deg: Vec3 = (0.0, 0.0, 0.0)  # camera optical axis along body +x at zero
    fov_h_deg: float = 90.0
    fov_v_deg: float = 73.7
    range_m: float = 30.0
    latency_s: float = 0.03  # exposure-to-detection delay the onboard pipeline compensates

    def validate(self) -> None:
        if not (16 <= self.width_px <= 8192 and 16 <= self.height_px <= 8192):
            raise CourseError(
                f"camera.width_px/height_px: must be in [16, 8192], got "
                f"{self.width_px}x{self.height_px}"
            )
        for name in ("fx_px", "fy_px"):
            _check_positive(f"camera.{name}", getattr(self, name), 1e5)
        _check_finite("camera.cx_px", self.cx_px)
        _check_finite("camera.cy_px", self.cy_px)
        if len(self.distortion) not in (4, 5, 8):
            raise CourseError(f"camera.distortion: need 4, 5 or 8 coefficients, got {len(self.distortion)}")
        for k in self.distortion:
            _check_finite("camera.distortion", k)
        _check_positive("camera.fov_h_deg", self.fov_h_deg, 179.0)
        _check_positive("camera.fov_v_deg", self.fov_v_deg, 179.0)
        _check_positive("camera.range_m", self.range_m, 1000.0)
        _check_finite("camera.latency_s", self.latency_s)
        if not 0.0 <= self.latency_s <= 1.0:
            raise CourseError(f"camera.latency_s: must be in [0, 1], got {self.latency_s}")

    @property
    def tan_half_fov_h(self) -> float:
        return math.tan(math.radians(self.fov_h_deg) / 2)

    @property
    def tan_half_fov_v(self) -> float:
        return math.tan(math.radians(self.fov_v_deg) / 2)


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in the NED course frame."""

    min_m: Vec3
    max_m: Vec3

    def validate(self, where: str) -> None:
        for i, axis in enumerate("xyz"):
            _check_range(f"{where}.{axis}", (self.min_m[i], self.max_m[i]), -1e4, 1e4)

    def contains(self, p: tuple[float, ...] | Any) -> bool:
        return all(self.min_m[i] <= p[i] <= self.max_m[i] for i in range(3))


@dataclass(frozen=True)
class Start:
    """Where an episode starts: the fixed point (FSP) or uniformly inside a region (RSP)."""

    fixed_m: Vec3
    random: Box


@dataclass(frozen=True)
class Course:
    name: str
    gates: tuple[Gate, ...]
    camera: Camera
    world: Box
    start: Start
    reach_radius_m: float = 0.4
    detection_noise_m: float = 0.03  # 1-sigma at zero range
    detection_noise_per_m: float = 0.01  # sigma growth per metre of range
    detection_dropout: float = 0.05  # probability that a visible gate is not detected in a frame
    source: str = field(default="<memory>", compare=False)
    # The file's schema picks the rules; it is not part of the course (v2 thesis == v1 thesis).
    schema: int = field(default=1, compare=False)

    def __post_init__(self) -> None:
        if not self.name or len(self.name) > 128:
            raise CourseError("course.name: must be 1..128 characters")
        if self.schema not in SCHEMA_VERSIONS:
            raise CourseError(f"course.schema: must be one of {list(SCHEMA_VERSIONS)}, got {self.schema}")
        self._check_gates()
        self.camera.validate()
        self.world.validate("world")
        self.start.random.validate("start.random")
        if not self.world.contains(self.start.fixed_m):
            raise CourseError(f"start.fixed_m: {self.start.fixed_m} is outside the world box")
        for corner in (self.start.random.min_m, self.start.random.max_m):
            if not self.world.contains(corner):
                raise CourseError("start.random: region must lie inside the world box")
        if self.schema >= 2:
            problem = course_layout.layout_problem(self)
            if problem:
                raise CourseError(problem)
        _check_positive("course.reach_radius_m", self.reach_radius_m, 5.0)
        _check_finite("course.detection_noise_m", self.detection_noise_m)
        if not 0.0 <= self.detection_noise_m <= 5.0:
            raise CourseError(f"course.detection_noise_m: must be in [0, 5], got {self.detection_noise_m}")
        _check_finite("course.detection_noise_per_m", self.detection_noise_per_m)
        if not 0.0 <= self.detection_noise_per_m <= 1.0:
            raise CourseError(
                f"course.detection_noise_per_m: must be in [0, 1], got {self.detection_noise_per_m}"
            )
        if not 0.0 <= self.detection_dropout < 1.0:
            raise CourseError(
                f"course.detection_dropout: must be in [0, 1), got {self.detection_dropout}"
            )

    def _check_gates(self) -> None:
        if not 1 <= len(self.gates) <= MAX_GATES:
            raise CourseError(f"gates: need 1..{MAX_GATES} gates, got {len(self.gates)}")
        for i, g in enumerate(self.gates):
            g.validate(f"gates[{i}]")
            if self.schema == 1 and g.v2_features():
                raise CourseError(f"gates[{i}]: {g.v2_features()[0]} needs [course] schema = 2")
        orders = [g.order for g in self.gates]
        if orders != sorted(orders) or len(set(orders)) != len(orders):
            raise CourseError(f"gates: order must be strictly increasing, got {orders}")
        if self.schema == 1:
            # v1's one layout rule (v2's heading rule is this rule for gates facing north).
            xs = [g.x_m for g in self.gates]
            if any(b <= a for a, b in itertools.pairwise(xs)):
                raise CourseError(f"gates: pivot x must increase along the course, got {xs}")
        all_ids = [i for g in self.gates for i in g.markers.ids]
        if len(set(all_ids)) != len(all_ids):
            raise CourseError("gates.markers.ids: a marker id is used by more than one gate")

    def nominal_centre_m(self, k: int) -> Vec3:
        """Gate ``k``'s centre at rest: the pivot plus the middle of its rod-length range,
        upright in the gate's plane (the fallback target before the gate's first detection)."""
        g = self.gates[k]
        if g.heading_deg == 0.0 and g.tilt_deg == 0.0:
            return (g.pivot_m[0], g.pivot_m[1], g.pivot_m[2] - g.rod_mid_m)
        c = gateframe.swing_centre_m(
            np.array(g.pivot_m), g.heading_rad, g.tilt_rad, g.rod_mid_m, 0.0
        )
        return (float(c[0]), float(c[1]), float(c[2]))

    def gate_by_marker(self) -> dict[int, int]:
        """Marker id -> gate index, for associating detections with gates."""
        return {mid: gi for gi, g in enumerate(self.gates) for mid in g.markers.ids}

    def v2_features(self) -> list[str]:
        """What about this course v1 geometry cannot express, each naming its gate (empty: the
        environment, the mock and the daemon fly it as they fly v1 courses)."""
        return [f"gates[{i}] {f}" for i, g in enumerate(self.gates) for f in g.v2_features()]


# ---------------------------------------------------------------------------------------------
# Loading


def parse_course(data: dict[str, Any], source: str = "<memory>") -> Course:
    """Build a validated :class:`Course` from a parsed TOML document (``onboard.course_toml``)."""
    # Imported here: the reader builds this module's classes, so it imports this module.
    from onboard.course_toml import parse

    return parse(data, source)


def load_course(path: str | Path | None = None, *, v2_geometry: bool = False) -> Course:
    """Load and validate a course file; ``None`` loads the bundled default (the thesis' two gates).

    ``v2_geometry=False`` (what the environment, mock and daemon pass today) refuses a course that
    needs v2 geometry (:meth:`Course.v2_features`): they would fly its gates as if they faced north.
    """
    if path is None:
        text = resources.files("onboard.data").joinpath("default_course.toml").read_bytes()
        return _load_text(text, "onboard/data/default_course.toml", v2_geometry)
    text = read_bounded(path, MAX_COURSE_BYTES, "course file", CourseError)
    return _load_text(text, str(Path(path)), v2_geometry)


def _load_text(text: bytes, source: str, v2_geometry: bool) -> Course:
    try:
        data = tomllib.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise CourseError(f"{source}: not valid TOML: {e}") from e
    try:
        course = parse_course(data, source)
    except CourseError as e:
        raise CourseError(f"{source}: {e}") from None
    features = course.v2_features()
    if features and not v2_geometry:
        more = f" and {len(features) - 2} more" if len(features) > 2 else ""
        raise CourseError(
            f"{source}: needs course schema v2 geometry ({'; '.join(features[:2])}{more}), which "
            "only contract-v2 code flies (a v2 model, the v2 environment, the mock's --course; "
            "docs/course.md)"
        )
    return course


def default_course() -> Course:
    return load_course(None)


def bundled_course_names() -> list[str]:
    """Names of the courses in ``onboard/data/courses/`` (``thesis``, ``slalom``, ``loop``, ...)."""
    folder = resources.files("onboard.data").joinpath("courses")
    return sorted(p.name[: -len(".toml")] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_bundled_course(name: str, *, v2_geometry: bool = False) -> Course:
    """A bundled course by name; ``v2_geometry`` as for :func:`load_course`."""
    names = bundled_course_names()
    if name not in names:
        raise CourseError(f"course {name!r}: not a bundled course; bundled: {names}")
    text = resources.files("onboard.data").joinpath("courses", f"{name}.toml").read_bytes()
    return _load_text(text, f"onboard/data/courses/{name}.toml", v2_geometry)

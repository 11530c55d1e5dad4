"""The course file: gates, their markers and motion ranges, the camera, the world box, the start box.

One schema read by the training environment, the mock's camera and the onboard detector, so the
three agree on where the gates are and what the camera sees. Frames: the NED course frame (x north
along the course, y east, z down; z = 0 is the ground). A gate swings in the y-z plane about its
pivot, like an inverted pendulum: ``c(t) = pivot + L (0, sin θ, -cos θ)``.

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

from onboard.textio import read_bounded

MAX_COURSE_BYTES = 64 * 1024
MAX_GATES = 16
MAX_MARKERS_PER_GATE = 16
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
    """ArUco markers on a gate, in the gate frame (x along the course, y east, z down, origin at
    the gate centre). Each marker's ``centres_m[i]`` is where marker ``ids[i]``'s centre sits on
    the gate's front face; markers face the approaching drone (-x)."""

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


@dataclass(frozen=True)
class Gate:
    """One gate: its place in the course and the ranges its swing is drawn from per episode."""

    order: int
    opening_m: float  # side of the square opening
    pivot_m: Vec3  # NED course frame; x is the gate's position along the course
    rod_length_m: Range
    amplitude_rad: Range
    phase_rad: Range
    omega_rad_s: Range
    markers: MarkerLayout

    @property
    def x_m(self) -> float:
        """Position along the course."""
        return self.pivot_m[0]

    def validate(self, where: str) -> None:
        _check_positive(f"{where}.opening_m", self.opening_m, 10.0)
        for v in self.pivot_m:
            _check_finite(f"{where}.pivot_m", v)
        _check_range(f"{where}.rod_length_m", self.rod_length_m, 0.1, 20.0)
        _check_range(f"{where}.amplitude_rad", self.amplitude_rad, 0.0, math.pi / 2)
        _check_range(f"{where}.phase_rad", self.phase_rad, -2 * math.pi, 2 * math.pi)
        _check_range(f"{where}.omega_rad_s", self.omega_rad_s, 0.0, 10.0)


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

    def __post_init__(self) -> None:
        if not self.name or len(self.name) > 128:
            raise CourseError("course.name: must be 1..128 characters")
        if not 1 <= len(self.gates) <= MAX_GATES:
            raise CourseError(f"gates: need 1..{MAX_GATES} gates, got {len(self.gates)}")
        for i, g in enumerate(self.gates):
            g.validate(f"gates[{i}]")
        orders = [g.order for g in self.gates]
        if orders != sorted(orders) or len(set(orders)) != len(orders):
            raise CourseError(f"gates: order must be strictly increasing, got {orders}")
        xs = [g.x_m for g in self.gates]
        if any(b <= a for a, b in itertools.pairwise(xs)):
            raise CourseError(f"gates: pivot x must increase along the course, got {xs}")
        all_ids = [i for g in self.gates for i in g.markers.ids]
        if len(set(all_ids)) != len(all_ids):
            raise CourseError("gates.markers.ids: a marker id is used by more than one gate")
        self.camera.validate()
        self.world.validate("world")
        self.start.random.validate("start.random")
        if not self.world.contains(self.start.fixed_m):
            raise CourseError(f"start.fixed_m: {self.start.fixed_m} is outside the world box")
        for corner in (self.start.random.min_m, self.start.random.max_m):
            if not self.world.contains(corner):
                raise CourseError("start.random: region must lie inside the world box")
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

    def nominal_centre_m(self, k: int) -> Vec3:
        """Gate ``k``'s centre at rest: the pivot plus the middle of its rod-length range,
        upright (the fallback target before the gate's first detection)."""
        g = self.gates[k]
        rod_m = 0.5 * (g.rod_length_m[0] + g.rod_length_m[1])
        return (g.pivot_m[0], g.pivot_m[1], g.pivot_m[2] - rod_m)

    def gate_by_marker(self) -> dict[int, int]:
        """Marker id -> gate index, for associating detections with gates."""
        return {mid: gi for gi, g in enumerate(self.gates) for mid in g.markers.ids}


# ---------------------------------------------------------------------------------------------
# Loading


class _Reader:
    """Typed access to one TOML table; every error names the dotted field."""

    def __init__(self, table: Any, where: str) -> None:
        if not isinstance(table, dict):
            raise CourseError(f"{where}: must be a table, got {type(table).__name__}")
        self.t = table
        self.where = where
        self.used: set[str] = set()

    def _name(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def has(self, key: str) -> bool:
        return key in self.t

    def raw(self, key: str, default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.t:
            if default is ...:
                raise CourseError(f"{self._name(key)}: missing required field")
            return default
        return self.t[key]

    def num(self, key: str, default: Any = ...) -> float:
        v = self.raw(key, default)
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise CourseError(f"{self._name(key)}: must be a number, got {v!r}")
        if not math.isfinite(float(v)):
            raise CourseError(f"{self._name(key)}: must be finite, got {v!r}")
        return float(v)

    def int_(self, key: str, default: Any = ...) -> int:
        v = self.raw(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise CourseError(f"{self._name(key)}: must be an integer, got {v!r}")
        return v

    def str_(self, key: str, default: Any = ...) -> str:
        v = self.raw(key, default)
        if not isinstance(v, str):
            raise CourseError(f"{self._name(key)}: must be a string, got {v!r}")
        return v

    def vec(self, key: str, n: int, default: Any = ...) -> tuple[float, ...]:
        v = self.raw(key, default)
        if not isinstance(v, list | tuple) or len(v) != n:
            raise CourseError(f"{self._name(key)}: must be a list of {n} numbers, got {v!r}")
        out = []
        for x in v:
            if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
                raise CourseError(f"{self._name(key)}: must be a list of {n} finite numbers")
            out.append(float(x))
        return tuple(out)

    def range_(self, key: str, default: Any = ...) -> Range:
        a, b = self.vec(key, 2, default)
        return (a, b)

    def table(self, key: str) -> _Reader:
        return _Reader(self.raw(key, {}), self._name(key))

    def done(self) -> None:
        unknown = set(self.t) - self.used
        if unknown:
            raise CourseError(f"{self.where or 'course file'}: unknown field(s) {sorted(unknown)}")


def _gate(r: _Reader) -> Gate:
    m = r.table("markers")
    ids = m.raw("ids")
    if not isinstance(ids, list) or not all(isinstance(i, int) and not isinstance(i, bool) for i in ids):
        raise CourseError(f"{m.where}.ids: must be a list of integers")
    centres_raw = m.raw("centres_m")
    if not isinstance(centres_raw, list):
        raise CourseError(f"{m.where}.centres_m: must be a list of [y, z] pairs")
    centres = []
    for c in centres_raw:
        if (
            not isinstance(c, list)
            or len(c) != 2
            or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in c)
        ):
            raise CourseError(f"{m.where}.centres_m: must be a list of [y, z] pairs")
        centres.append((float(c[0]), float(c[1])))
    markers = MarkerLayout(
        dictionary=m.str_("dictionary", "DICT_4X4_50"),
        ids=tuple(ids),
        size_m=m.num("size_m"),
        centres_m=tuple(centres),
    )
    m.done()
    pivot = r.vec("pivot_m", 3)
    g = Gate(
        order=r.int_("order"),
        opening_m=r.num("opening_m"),
        pivot_m=(pivot[0], pivot[1], pivot[2]),
        rod_length_m=r.range_("rod_length_m"),
        amplitude_rad=r.range_("amplitude_rad"),
        phase_rad=r.range_("phase_rad", [0.0, 2 * math.pi]),
        omega_rad_s=r.range_("omega_rad_s", [0.45, 0.90]),
        markers=markers,
    )
    r.done()
    return g


def _box(r: _Reader) -> Box:
    lo, hi = r.vec("min_m", 3), r.vec("max_m", 3)
    r.done()
    return Box(min_m=(lo[0], lo[1], lo[2]), max_m=(hi[0], hi[1], hi[2]))


def _camera(r: _Reader) -> Camera:
    d = Camera()
    mount = r.vec("mount_xyz_m", 3, list(d.mount_xyz_m))
    rpy = r.vec("mount_rpy_deg", 3, list(d.mount_rpy_deg))
    dist = r.raw("distortion", list(d.distortion))
    if not isinstance(dist, list) or not all(
        isinstance(x, int | float) and not isinstance(x, bool) for x in dist
    ):
        raise CourseError("camera.distortion: must be a list of numbers")
    cam = Camera(
        width_px=r.int_("width_px", d.width_px),
        height_px=r.int_("height_px", d.height_px),
        fx_px=r.num("fx_px", d.fx_px),
        fy_px=r.num("fy_px", d.fy_px),
        cx_px=r.num("cx_px", d.cx_px),
        cy_px=r.num("cy_px", d.cy_px),
        distortion=tuple(float(x) for x in dist),
        mount_xyz_m=(mount[0], mount[1], mount[2]),
        mount_rpy_deg=(rpy[0], rpy[1], rpy[2]),
        fov_h_deg=r.num("fov_h_deg", d.fov_h_deg),
        fov_v_deg=r.num("fov_v_deg", d.fov_v_deg),
        range_m=r.num("range_m", d.range_m),
        latency_s=r.num("latency_s", d.latency_s),
    )
    r.done()
    return cam


def parse_course(data: dict[str, Any], source: str = "<memory>") -> Course:
    """Build a validated :class:`Course` from a parsed TOML document."""
    top = _Reader(data, "")
    c = top.table("course")
    name = c.str_("name")
    reach = c.num("reach_radius_m", 0.4)
    noise = c.num("detection_noise_m", 0.03)
    noise_per_m = c.num("detection_noise_per_m", 0.01)
    dropout = c.num("detection_dropout", 0.05)
    c.done()
    gates_raw = top.raw("gates")
    if not isinstance(gates_raw, list) or not gates_raw:
        raise CourseError("gates: need at least one [[gates]] table")
    if len(gates_raw) > MAX_GATES:
        raise CourseError(f"gates: at most {MAX_GATES} gates, got {len(gates_raw)}")
    gates = tuple(_gate(_Reader(g, f"gates[{i}]")) for i, g in enumerate(gates_raw))
    camera = _camera(top.table("camera"))
    world = _box(top.table("world"))
    s = top.table("start")
    fixed = s.vec("fixed_m", 3)
    random_box = _box(s.table("random"))
    s.done()
    top.done()
    return Course(
        name=name,
        gates=gates,
        camera=camera,
        world=world,
        start=Start(fixed_m=(fixed[0], fixed[1], fixed[2]), random=random_box),
        reach_radius_m=reach,
        detection_noise_m=noise,
        detection_noise_per_m=noise_per_m,
        detection_dropout=dropout,
        source=source,
    )


def load_course(path: str | Path | None = None) -> Course:
    """Load and validate a course file; ``None`` loads the bundled default (the thesis' two gates)."""
    if path is None:
        text = resources.files("onboard.data").joinpath("default_course.toml").read_bytes()
        source = "onboard/data/default_course.toml"
    else:
        text = read_bounded(path, MAX_COURSE_BYTES, "course file", CourseError)
        source = str(Path(path))
    try:
        data = tomllib.loads(text.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise CourseError(f"{source}: not valid TOML: {e}") from e
    try:
        return parse_course(data, source)
    except CourseError as e:
        raise CourseError(f"{source}: {e}") from None


def default_course() -> Course:
    return load_course(None)

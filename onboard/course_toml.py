"""The course file's TOML form: reading it into ``onboard.course``'s classes, and writing it back.

Reading: every value is type-checked on the way in and every error names the dotted field
(``gates[1].omega_rad_s: must be a list of 2 numbers``); a key the schema does not know is an
error, so a typo never falls back to a default. The classes themselves check ranges and layout.
Which keys a gate may carry depends on ``[course] schema`` (``docs/course.md``).

Writing: :func:`dump_course` writes any course as a schema-v2 file that :func:`parse` reads back
into an equal course (floats are written with ``repr``, which round-trips every bit).

Use :func:`onboard.course.load_course` / :func:`onboard.course.parse_course`, not this module.
"""

from __future__ import annotations

import json
import math
from typing import Any

from onboard.course import (
    _SWING_FIELDS,
    MAX_GATES,
    SCHEMA_VERSIONS,
    Box,
    Camera,
    Course,
    CourseError,
    Gate,
    MarkerLayout,
    Range,
    Start,
)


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


def _markers(m: _Reader) -> MarkerLayout:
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
    return markers


#: Gate keys only schema v2 knows.
_V2_GATE_FIELDS = ("centre_m", "heading_deg", "tilt_deg")


def _gate(r: _Reader, schema: int) -> Gate:
    markers = _markers(r.table("markers"))
    if schema == 1:
        for key in _V2_GATE_FIELDS:
            if r.has(key):
                raise CourseError(f"{r.where}.{key}: a schema-2 field; set [course] schema = 2")
        swinging = True
    else:
        if r.has("centre_m") == r.has("pivot_m"):
            raise CourseError(f"{r.where}: give exactly one of centre_m (a static gate) or pivot_m "
                              "(a swinging gate)")
        swinging = r.has("pivot_m")
        for key in _SWING_FIELDS:
            if not swinging and r.has(key):
                raise CourseError(f"{r.where}.{key}: only a swinging gate (pivot_m) has a swing; "
                                  "this one is static (centre_m)")
    pos = r.vec("pivot_m" if swinging else "centre_m", 3)
    zero = (0.0, 0.0)
    g = Gate(
        order=r.int_("order"),
        opening_m=r.num("opening_m"),
        pivot_m=(pos[0], pos[1], pos[2]),
        rod_length_m=r.range_("rod_length_m") if swinging else zero,
        amplitude_rad=r.range_("amplitude_rad") if swinging else zero,
        phase_rad=r.range_("phase_rad", [0.0, 2 * math.pi]) if swinging else zero,
        omega_rad_s=r.range_("omega_rad_s", [0.45, 0.90]) if swinging else zero,
        markers=markers,
        heading_deg=r.num("heading_deg", 0.0) if schema >= 2 else 0.0,
        tilt_deg=r.num("tilt_deg", 0.0) if schema >= 2 else 0.0,
        swinging=swinging,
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


def parse(data: dict[str, Any], source: str = "<memory>") -> Course:
    """Build a validated :class:`Course` from a parsed TOML document."""
    top = _Reader(data, "")
    c = top.table("course")
    schema = c.int_("schema", 1)
    if schema not in SCHEMA_VERSIONS:
        raise CourseError(f"course.schema: must be one of {list(SCHEMA_VERSIONS)}, got {schema}")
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
    gates = tuple(_gate(_Reader(g, f"gates[{i}]"), schema) for i, g in enumerate(gates_raw))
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
        schema=schema,
    )


# ---------------------------------------------------------------------------------------------
# Writing


def _toml(v: object) -> str:
    """A TOML value for the types a course holds (floats keep every bit: repr round-trips)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        # JSON's escapes are TOML's, except DEL, which TOML wants escaped too.
        return json.dumps(v, ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {type(v).__name__}")


def _table(header: str, pairs: list[tuple[str, object]]) -> list[str]:
    return [f"\n{header}", *(f"{k} = {_toml(v)}" for k, v in pairs)]


def dump_course(course: Course) -> str:
    """``course`` as a schema-v2 TOML file; parsing it gives a course equal to ``course``."""
    lines = ["# A course written by onboard.course_toml.dump_course (schema v2, docs/course.md)."]
    lines += _table("[course]", [
        ("schema", 2), ("name", course.name), ("reach_radius_m", course.reach_radius_m),
        ("detection_noise_m", course.detection_noise_m),
        ("detection_noise_per_m", course.detection_noise_per_m),
        ("detection_dropout", course.detection_dropout),
    ])
    for g in course.gates:
        pairs: list[tuple[str, object]] = [
            ("order", g.order), ("opening_m", g.opening_m), (g.position_field, g.pivot_m),
            ("heading_deg", g.heading_deg), ("tilt_deg", g.tilt_deg),
        ]
        if g.swinging:
            pairs += [(k, getattr(g, k)) for k in ("rod_length_m", "amplitude_rad", "phase_rad",
                                                   "omega_rad_s")]
        m = g.markers
        lines += _table("[[gates]]", pairs)
        lines += _table("[gates.markers]", [
            ("dictionary", m.dictionary), ("ids", m.ids), ("size_m", m.size_m),
            ("centres_m", [list(c) for c in m.centres_m]),
        ])
    cam = course.camera
    lines += _table("[camera]", [(k, getattr(cam, k)) for k in (
        "width_px", "height_px", "fx_px", "fy_px", "cx_px", "cy_px", "distortion", "mount_xyz_m",
        "mount_rpy_deg", "fov_h_deg", "fov_v_deg", "range_m", "latency_s")])
    lines += _table("[world]", [("min_m", course.world.min_m), ("max_m", course.world.max_m)])
    lines += _table("[start]", [("fixed_m", course.start.fixed_m)])
    lines += _table("[start.random]", [("min_m", course.start.random.min_m),
                                       ("max_m", course.start.random.max_m)])
    return "\n".join(lines) + "\n"

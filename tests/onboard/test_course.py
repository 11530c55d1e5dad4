from __future__ import annotations

import copy
import dataclasses
import itertools
import math
import random
import tomllib
from importlib import resources
from pathlib import Path

import pytest

from onboard.course import (
    Box,
    Camera,
    Course,
    CourseError,
    Gate,
    MarkerLayout,
    Start,
    bundled_course_names,
    load_bundled_course,
    load_course,
    parse_course,
)
from onboard.course_toml import dump_course
from tests.reliability._fuzz_inputs import _text_input


def _default_doc() -> dict:
    text = resources.files("onboard.data").joinpath("default_course.toml").read_text()
    return tomllib.loads(text)


def test_default_course_is_the_thesis_two_gates() -> None:
    c = load_course()
    assert len(c.gates) == 2
    assert [g.order for g in c.gates] == [1, 2]
    assert c.gates[0].x_m < c.gates[1].x_m
    for g in c.gates:
        assert g.omega_rad_s == (0.45, 0.90)
    assert c.gate_by_marker() == {0: 0, 1: 0, 2: 0, 3: 0, 4: 1, 5: 1, 6: 1, 7: 1}
    assert c.world.contains(c.start.fixed_m)


def _mutate(path: list, value: object) -> dict:
    return _mutated(_default_doc(), path, value)


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        (["gates", 0, "opening_m"], KeyError, r"gates\[0\]\.opening_m: missing required field"),
        (["camera", "fov_h_deg"], -10.0, r"camera\.fov_h_deg: must be in \(0, 179"),
        (["gates", 1, "opening_m"], -1.5, r"gates\[1\]\.opening_m: must be in \(0, 10"),
        (["gates", 0, "omega_rad_s"], [0.9, 0.45], r"gates\[0\]\.omega_rad_s: inverted range"),
        (["gates", 0, "amplitude_rad"], [0.1, 3.0], r"gates\[0\]\.amplitude_rad: .*outside"),
        (["gates", 0, "rod_length_m"], "long", r"gates\[0\]\.rod_length_m: must be a list of 2"),
        (["world", "min_m"], [30.0, -6.0, -6.0], r"world\.x: inverted range"),
        (["start", "fixed_m"], [0.0, 0.0, 5.0], r"start\.fixed_m: .* outside the world box"),
        (["course", "detection_dropout"], 1.0, r"course\.detection_dropout: must be in \[0, 1\)"),
        (["course", "name"], KeyError, r"course\.name: missing required field"),
        (["camera", "colour"], "red", r"camera: unknown field\(s\) \['colour'\]"),
        (["gates", 1, "markers", "ids"], [0, 9, 10, 11], r"marker id is used by more than one"),
        (["camera", "distortion"], [0.0, math.nan, 0.0, 0.0, 0.0], r"camera\.distortion: must be finite"),
    ],
)
def test_bad_course_names_the_field(path: list, value: object, message: str) -> None:
    with pytest.raises(CourseError, match=message):
        parse_course(_mutate(path, value))


def test_gates_out_of_order_are_refused() -> None:
    doc = _default_doc()
    doc["gates"][1]["pivot_m"] = [4.0, 0.0, 0.0]
    with pytest.raises(CourseError, match="pivot x must increase"):
        parse_course(doc)


def test_file_errors_name_the_file(tmp_path: Path) -> None:
    p = tmp_path / "c.toml"
    p.write_text("this is = = not toml")
    with pytest.raises(CourseError, match=r"c\.toml: not valid TOML"):
        load_course(p)
    with pytest.raises(CourseError, match="cannot read course file"):
        load_course(tmp_path / "missing.toml")
    p.write_bytes(b"#" * 70_000)
    with pytest.raises(CourseError, match="more than"):
        load_course(p)


def test_round_trip_through_a_file(tmp_path: Path) -> None:
    src = resources.files("onboard.data").joinpath("default_course.toml").read_text()
    p = tmp_path / "course.toml"
    p.write_text(src.replace("reach_radius_m = 0.4", "reach_radius_m = 0.3"))
    c = load_course(p)
    assert c.reach_radius_m == 0.3
    assert c.source == str(p)


# ---------------------------------------------------------------------------------------------
# Schema v2 (issue 12): v1 unchanged, v2 round-trips, bundled courses, field-named errors


def _bundled_doc(name: str) -> dict:
    text = resources.files("onboard.data").joinpath("courses", f"{name}.toml").read_text()
    return tomllib.loads(text)


def _mutated(doc: dict, path: list, value: object) -> dict:
    """A copy of ``doc`` with ``path`` set to ``value`` (``KeyError``: the key removed)."""
    doc = copy.deepcopy(doc)
    node = doc
    for key in path[:-1]:
        node = node[key]
    if value is KeyError:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return doc


def test_v1_file_gives_the_course_it_gave_before_v2() -> None:
    """The default (v1) file builds the very object v1's constructor arguments build: the new
    Gate fields default to a north-facing, untilted, swinging gate."""
    doc = _default_doc()
    gates = tuple(
        Gate(
            order=g["order"], opening_m=g["opening_m"], pivot_m=tuple(g["pivot_m"]),
            rod_length_m=tuple(g["rod_length_m"]), amplitude_rad=tuple(g["amplitude_rad"]),
            phase_rad=tuple(g["phase_rad"]), omega_rad_s=tuple(g["omega_rad_s"]),
            markers=MarkerLayout(g["markers"]["dictionary"], tuple(g["markers"]["ids"]),
                                 g["markers"]["size_m"],
                                 tuple(tuple(c) for c in g["markers"]["centres_m"])),
        )
        for g in doc["gates"]
    )
    cam = Camera(**{k: tuple(v) if isinstance(v, list) else v for k, v in doc["camera"].items()})
    expected = Course(
        name=doc["course"]["name"], gates=gates, camera=cam,
        world=Box(tuple(doc["world"]["min_m"]), tuple(doc["world"]["max_m"])),
        start=Start(tuple(doc["start"]["fixed_m"]),
                    Box(tuple(doc["start"]["random"]["min_m"]), tuple(doc["start"]["random"]["max_m"]))),
        reach_radius_m=0.4, detection_noise_m=0.03, detection_noise_per_m=0.01, detection_dropout=0.05,
    )
    c = load_course()
    assert c == expected
    assert c.schema == 1
    assert c.v2_features() == []
    assert [(g.heading_deg, g.tilt_deg, g.swinging) for g in c.gates] == [(0.0, 0.0, True)] * 2
    assert [c.nominal_centre_m(k) for k in range(2)] == [(8.0, 0.0, -2.5), (16.0, 0.0, -2.5)]


def test_v1_keeps_v1_rules_only() -> None:
    """v2's spacing rule is not applied to v1 files: a v1 file with gates 1 m apart still loads;
    the same layout in v2 is refused."""
    doc = _mutated(_default_doc(), ["gates", 1, "pivot_m"], [9.0, 0.0, 0.0])
    assert parse_course(doc).gates[1].pivot_m == (9.0, 0.0, 0.0)
    doc["course"]["schema"] = 2
    with pytest.raises(CourseError, match=r"gates\[1\]\.pivot_m: gates too close: 1\.00 m from gates\[0\]"):
        parse_course(doc)


def test_thesis_v2_equals_the_v1_default() -> None:
    v2 = load_bundled_course("thesis")  # needs no v2 geometry: loads for today's consumers
    assert v2 == load_course()
    assert (v2.schema, v2.source) == (2, "onboard/data/courses/thesis.toml")


def test_bundled_courses_load_and_are_what_their_names_say() -> None:
    assert {"thesis", "slalom", "loop"} <= set(bundled_course_names())
    for name in bundled_course_names():
        c = load_bundled_course(name, v2_geometry=True)
        assert c.schema == 2 and len(c.gates) >= 1
    slalom = load_bundled_course("slalom", v2_geometry=True)
    assert [g.heading_deg for g in slalom.gates] == [45.0, -45.0, 45.0, -45.0, 45.0]
    assert not any(g.swinging for g in slalom.gates)
    loop = load_bundled_course("loop", v2_geometry=True)
    headings = [g.heading_deg for g in loop.gates]
    assert len(headings) == 6
    assert sum(b - a for a, b in itertools.pairwise(headings)) == 360.0
    assert all(0.0 < b - a < 90.0 for a, b in itertools.pairwise(headings))
    assert [g.swinging for g in loop.gates].count(True) == 2


@pytest.mark.parametrize("name", ["slalom", "loop"])
def test_today_s_consumers_are_refused_a_v2_course(name: str, tmp_path: Path) -> None:
    pattern = rf"courses/{name}\.toml: needs course schema v2 geometry \(gates\[\d\] static"
    with pytest.raises(CourseError, match=pattern):
        load_bundled_course(name)
    p = tmp_path / f"{name}.toml"
    p.write_text(resources.files("onboard.data").joinpath("courses", f"{name}.toml").read_text())
    with pytest.raises(CourseError, match=r"only contract-v2 code flies"):
        load_course(p)
    assert load_course(p, v2_geometry=True) == load_bundled_course(name, v2_geometry=True)


def test_unknown_bundled_course_is_named() -> None:
    with pytest.raises(CourseError, match=r"'spiral': not a bundled course; bundled: \[.*'slalom'"):
        load_bundled_course("spiral")


@pytest.mark.parametrize("name", ["default", "thesis", "slalom", "loop"])
def test_schema_v2_round_trips(name: str, tmp_path: Path) -> None:
    c = load_course() if name == "default" else load_bundled_course(name, v2_geometry=True)
    text = dump_course(c)
    back = parse_course(tomllib.loads(text))
    assert back == c
    assert back.schema == 2
    assert [g.swinging for g in back.gates] == [g.swinging for g in c.gates]
    assert dump_course(back) == text
    p = tmp_path / "c.toml"
    p.write_text(text)
    assert load_course(p, v2_geometry=True) == c


def test_tilted_gate_round_trips_and_tilts_its_nominal_centre() -> None:
    thesis = load_course()
    g0 = dataclasses.replace(thesis.gates[0], tilt_deg=30.0)
    c = dataclasses.replace(thesis, gates=(g0, thesis.gates[1]), schema=2)
    # The rod points up the tilted face: pivot - L (sin 30, 0, cos 30) with L = 2.5 m.
    x, y, z = c.nominal_centre_m(0)
    assert (x, y, z) == pytest.approx((8.0 - 1.25, 0.0, -2.5 * math.sqrt(3) / 2), abs=1e-12)
    assert c.v2_features() == ["gates[0] tilt_deg = 30"]
    back = parse_course(tomllib.loads(dump_course(c)))
    assert back == c and back.gates[0].tilt_deg == 30.0
    with pytest.raises(CourseError, match=r"gates\[0\]: tilt_deg = 30 needs \[course\] schema = 2"):
        dataclasses.replace(c, schema=1)


@pytest.mark.parametrize(
    ("course", "path", "value", "message"),
    [
        ("slalom", ["gates", 1, "centre_m"], [9.0, 0.0, -2.5],
         r"gates\[1\]\.centre_m: gates too close: 1\.00 m from gates\[0\], need at least 3\.00 m"),
        ("slalom", ["gates", 1, "heading_deg"], 180.0,
         r"gates\[1\]\.heading_deg: 180 points the course backwards into gates\[0\] \(180 deg off"),
        ("slalom", ["gates", 1, "centre_m"], [2.0, 6.0, -2.5], None),  # filled in below
        ("slalom", ["gates", 0, "heading_deg"], 135.0,
         r"gates\[0\]\.heading_deg: 135 faces away from start\.fixed_m \(135 deg off"),
        ("slalom", ["start", "fixed_m"], [-10.0, 0.0, -2.5], r"start\.fixed_m: .* outside the world box"),
        ("slalom", ["gates", 4, "centre_m"], [50.0, 0.0, -2.5],
         r"gates\[4\]\.centre_m: centre \(50\.00, 0\.00, -2\.50\), outside the world box"),
        ("loop", ["gates", 0, "pivot_m"], [10.0, -5.0, 0.0],
         r"gates\[0\]\.pivot_m: the gate's centre reaches \(.*, -6\.\d\d, .*\), outside the world box"),
        ("slalom", ["gates", 0, "tilt_deg"], 75.0, r"gates\[0\]\.tilt_deg: must be in \[-60, 60\], got 75"),
        ("slalom", ["gates", 0, "heading_deg"], "north", r"gates\[0\]\.heading_deg: must be a number"),
        ("slalom", ["gates", 0, "heading_deg"], math.nan, r"gates\[0\]\.heading_deg: must be finite"),
        ("slalom", ["gates", 0, "heading_deg"], 400.0, r"gates\[0\]\.heading_deg: must be in \[-360, 360\]"),
        ("slalom", ["gates", 0, "centre_m"], [8.0, 0.0], r"gates\[0\]\.centre_m: must be a list of 3"),
        ("slalom", ["gates", 0, "pivot_m"], [8.0, 0.0, 0.0], r"gates\[0\]: give exactly one of centre_m"),
        ("slalom", ["gates", 0, "centre_m"], KeyError, r"gates\[0\]: give exactly one of centre_m"),
        ("slalom", ["gates", 0, "rod_length_m"], [2.0, 3.0],
         r"gates\[0\]\.rod_length_m: only a swinging gate \(pivot_m\) has a swing"),
        ("loop", ["gates", 0, "omega_rad_s"], [0.9, 0.45], r"gates\[0\]\.omega_rad_s: inverted range"),
        ("slalom", ["gates", 2, "yaw_deg"], 3.0, r"gates\[2\]: unknown field\(s\) \['yaw_deg'\]"),
        ("slalom", ["course", "schema"], 3, r"course\.schema: must be one of \[1, 2\], got 3"),
        ("slalom", ["course", "schema"], "2", r"course\.schema: must be an integer"),
        ("slalom", ["gates", 3, "markers", "centres_m"], [[0.0, math.inf]] * 4,
         r"markers\.centres_m: must be finite"),
    ],
)
def test_bad_v2_course_names_the_field(course: str, path: list, value: object, message: str | None) -> None:
    doc = _mutated(_bundled_doc(course), path, value)
    if message is None:
        # gates[1] moved to the side of gates[0] and facing east is flown through away from
        # gates[0], but lies exactly abeam (90 deg) of gates[0]'s normal: behind it, not ahead.
        doc["gates"][1]["heading_deg"] = 90.0
        message = r"gates\[1\]\.centre_m: lies behind gates\[0\] \(90 deg off gates\[0\]'s normal"
    with pytest.raises(CourseError, match=message):
        parse_course(doc)


def test_v1_file_with_a_v2_field_says_which_schema() -> None:
    doc = _mutated(_default_doc(), ["gates", 0, "heading_deg"], 10.0)
    with pytest.raises(CourseError, match=r"gates\[0\]\.heading_deg: a schema-2 field; set \[course\]"):
        parse_course(doc)


@pytest.mark.parametrize("name", ["slalom", "loop"])
def test_mutated_v2_files_are_refused_by_name_or_round_trip(name: str) -> None:
    """The reliability fuzzer's text mutations of a v2 file: each is a CourseError or a course
    that writes and reads back equal (tests/reliability fuzzes the v1 default the same way)."""
    seed = resources.files("onboard.data").joinpath("courses", f"{name}.toml").read_bytes()
    outcomes = {"refused": 0, "accepted": 0}
    for i in range(300):
        data = _text_input(random.Random(i), seed)
        try:
            doc = tomllib.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, tomllib.TOMLDecodeError):
            continue
        try:
            c = parse_course(doc)
        except CourseError:
            outcomes["refused"] += 1
            continue
        assert parse_course(tomllib.loads(dump_course(c))) == c
        outcomes["accepted"] += 1
    assert outcomes["refused"] > 0 and outcomes["accepted"] > 0

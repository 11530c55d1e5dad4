from __future__ import annotations

import copy
import tomllib
from importlib import resources
from pathlib import Path

import pytest

from onboard.course import CourseError, load_course, parse_course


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
    doc = copy.deepcopy(_default_doc())
    node = doc
    for key in path[:-1]:
        node = node[key]
    if value is KeyError:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return doc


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

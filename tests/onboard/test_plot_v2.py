"""The v2 flight log's fields (the course from above, yaw in and out, crossings) and the plot
drawn from them: each gate's heading, the vehicle's yaw, pass points along the normals."""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from onboard import flightlog, plot
from onboard.course import load_bundled_course
from onboard.estimation import TrackerConfig
from onboard.pipeline import Measurement, TickOutput

SLALOM_FILE = str(resources.files("onboard.data").joinpath("courses", "slalom.toml"))


def _out(yaw_deg: float, crossings=None) -> TickOutput:
    return TickOutput((1.0, 0.5, 0.0), False, "ok", False, 0, False, [], [0.1] * 13, [0.1] * 3,
                      0.0, ["ok"], [[8.0, 0.0, -2.5]], {"total": 10.0}, yaw_deg,
                      crossings or [])


def test_tick_record_carries_yaw_in_and_out_and_the_crossings() -> None:
    m = Measurement(0, 1.0, (8.0, 0.0, -2.5), 6.0)
    rec = flightlog.tick_record(1.0, "fly", "OFFBOARD", [0, 0, -2.5], [1, 0, 0], [m],
                                _out(12.5, [[0, "passed", 0.05]]), True, 200.0, yaw_rad=0.2)
    assert rec["yaw"] == 0.2 and rec["yaw_sp"] == 12.5
    assert rec["xing"] == [[0, "passed", 0.05]]
    assert "xing" not in flightlog.tick_record(1.0, "fly", None, [0, 0, 0], [0, 0, 0], [],
                                               _out(0.0), True)


def test_gates_from_above_gives_each_gate_s_pose() -> None:
    gates = flightlog.gates_from_above(load_bundled_course("slalom", v2_geometry=True))
    assert [g["heading_deg"] for g in gates] == [45.0, -45.0, 45.0, -45.0, 45.0]
    assert [g["centre_m"] for g in gates] == [[8.0 * (k + 1), 0.0, -2.5] for k in range(5)]
    s = math.sqrt(0.5)
    assert gates[1]["normal"] == pytest.approx([s, -s, 0.0])
    assert not any(g["swinging"] for g in gates) and gates[0]["pivot_m"] is None
    thesis = flightlog.gates_from_above(load_bundled_course("thesis"))
    assert thesis[0]["pivot_m"] == [8.0, 0.0, 0.0] and thesis[0]["normal"] == [1.0, 0.0, 0.0]


def _slalom_log(tmp_path: Path) -> Path:
    """A log of a made-up weave through the slalom: y = -(8/pi) sin(pi x / 8), facing along it."""
    course = load_bundled_course("slalom", v2_geometry=True)
    header = flightlog.header_for(SLALOM_FILE, "m.onnx", "0" * 64, "3d-pursuit-continuous",
                                  TrackerConfig(), TrackerConfig(), 3.0, [g.x_m for g in course.gates],
                                  {"gates": flightlog.gates_from_above(course)})
    log = flightlog.FlightLog(tmp_path / "log", header)
    xs = np.linspace(0.0, 44.0, 400)
    ys = -(8.0 / math.pi) * np.sin(math.pi * xs / 8.0)
    for k, (x, y) in enumerate(zip(xs, ys, strict=True)):
        yaw = math.atan2(-math.cos(math.pi * x / 8.0), 1.0)  # dy/dx of the weave
        log.write(flightlog.tick_record(0.05 * k, "fly", "OFFBOARD", [x, y, -2.5], [3, 0, 0], [],
                                        _out(math.degrees(yaw)), True, 100.0, yaw_rad=yaw))
    log.close()
    return tmp_path / "log"


def test_pass_points_are_along_each_gate_s_normal(tmp_path: Path) -> None:
    header, records = flightlog.read_log(_slalom_log(tmp_path))
    pos = np.array([r["pos"] for r in records if r["kind"] == "tick"])
    found = plot.pass_points(pos, header["gate_x_m"], header["gates"])
    assert [k for k, _ in found] == [0, 1, 2, 3, 4]
    for k, p in found:  # the weave crosses the line at each gate's centre
        assert p[:2] == pytest.approx([8.0 * (k + 1), 0.0], abs=0.05)
    # A gate the track never goes through has no pass point, however far its plane reaches.
    far = [{"centre_m": [8.0, 30.0, -2.5], "normal": [1.0, 0.0, 0.0], "opening_m": 1.5}]
    assert plot.pass_points(pos, [], far) == []


def test_figure_draws_the_headings_and_the_yaw(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from matplotlib.quiver import Quiver

    fig = plot.figure(_slalom_log(tmp_path))
    top = fig.axes[0]
    arrows = {q.get_label(): q for q in top.collections if isinstance(q, Quiver)}
    assert set(arrows) == {"gate heading (normal)", "vehicle yaw"}
    heads = arrows["gate heading (normal)"]
    s = math.sqrt(0.5)
    assert np.allclose(heads.U, [s] * 5) and np.allclose(heads.V, [s, -s, s, -s, s])
    assert np.allclose(heads.X, [8, 16, 24, 32, 40]) and np.allclose(heads.Y, 0.0)
    assert len(arrows["vehicle yaw"].U) == 40  # every 10th of 400 ticks
    labels = [t.get_text() for t in top.get_legend().get_texts()]
    assert {"gate heading (normal)", "vehicle yaw", "pass point", "vehicle"} <= set(labels)
    passes = [ln for ln in top.get_lines() if ln.get_marker() == "x"]
    assert [float(ln.get_xdata()[0]) for ln in passes] == pytest.approx([8, 16, 24, 32, 40], abs=0.05)
    # Static gates: their openings, across the normal (one green line per gate).
    openings = [ln for ln in top.get_lines() if ln.get_color() == "tab:green"]
    assert len(openings) == 5
    x, y = openings[0].get_xdata(), openings[0].get_ydata()
    assert np.hypot(x[1] - x[0], y[1] - y[0]) == pytest.approx(1.5)
    assert (x[1] - x[0]) * s + (y[1] - y[0]) * s == pytest.approx(0.0, abs=1e-12)
    assert plot.plot(tmp_path / "log").stat().st_size > 10_000


def test_the_ulog_carries_the_yaw(tmp_path: Path) -> None:
    pyulog = pytest.importorskip("pyulog")
    log = _slalom_log(tmp_path)
    _, records = flightlog.read_log(log)
    ticks = [r for r in records if r["kind"] == "tick"]
    yaw = pyulog.ULog(str(log / "flight.ulg")).get_dataset("kfrl_yaw").data
    assert list(yaw["yaw_rad"]) == [r["yaw"] for r in ticks]
    assert list(yaw["yaw_setpoint_deg"]) == [r["yaw_sp"] for r in ticks]


def test_title_names_the_flown_course_for_a_v2_model(tmp_path: Path) -> None:
    from onboard import contract_v2

    v2 = {"scenario": "3d-random_course-continuous", "contract_version": contract_v2.CONTRACT_VERSION,
          "contract": contract_v2.metadata("3d-random_course-continuous", "slalom")}
    assert plot.title(v2, tmp_path / "run7") == (
        "kfrl: course slalom (contract v2, trained on 3d-random_course-continuous), log run7")
    v1 = {"scenario": "3d-RSP_DG-continuous", "contract_version": "kfrl-contract/1",
          "contract": {"kfrl.scenario": "3d-RSP_DG-continuous"}}
    assert plot.title(v1, tmp_path / "run7") == "kfrl: 3d-RSP_DG-continuous, log run7"

"""Contract v2 flights of the daemon (in this process, real MAVSDK) against the mock PX4.

``test_v2_pursuit_turns_to_face_offset_gates`` runs on today's mock: a v1-geometry course (every
gate faces north, which the mock renders) whose gates sit 2 m left and right of the line, so the
yaw rule must turn the vehicle both ways, and the mock's detections camera sees the gates from
the vehicle's true yaw. ``test_v2_pursuit_flies_the_slalom`` flies the v2 pursuit baseline through the
mock's slalom (gates at any heading, rendered from the vehicle's yaw), judged by the mock's ground
truth along each gate's normal.
"""

from __future__ import annotations

import math
from dataclasses import replace
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from onboard import daemon, flightlog
from onboard.course import load_course
from onboard.course_toml import dump_course
from sitl.control import MockControl
from tests.onboard._daemon_support import config_for, forward_passes, running_mock, setpoints, truth
from tests.onboard.pursuit_model import build_pursuit_v2_onnx

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]


@pytest.fixture(scope="module")
def v2_model(tmp_path_factory) -> Path:
    pytest.importorskip("onnx")
    return build_pursuit_v2_onnx(tmp_path_factory.mktemp("models") / "pursuit_v2.onnx")


def _offset_course(path: Path) -> Path:
    """The default course with its gates still (zero swing) at y = +2 m and y = -2 m."""
    c = load_course(None)
    still = {"rod_length_m": (2.5, 2.5), "amplitude_rad": (0.0, 0.0), "phase_rad": (0.0, 0.0),
             "omega_rad_s": (0.0, 0.0)}
    gates = (replace(c.gates[0], pivot_m=(8.0, 2.0, 0.0), **still),
             replace(c.gates[1], pivot_m=(16.0, -2.0, 0.0), **still))
    path.write_text(dump_course(replace(c, name="offset", gates=gates)))
    assert not load_course(path).v2_features()  # the mock flies it today
    return path


def _flying_ticks(log: Path) -> list[dict]:
    _, records = flightlog.read_log(log)
    return [r for r in records if r.get("kind") == "tick" and r["phase"] == "fly" and r["sent"]]


def test_v2_pursuit_turns_to_face_offset_gates(tmp_path: Path, v2_model: Path) -> None:
    course = _offset_course(tmp_path / "offset.toml")
    with running_mock(tmp_path / "mock", seed=5, camera="detections",
                      extra=["--course", str(course)]) as mock:
        cfg = replace(config_for(mock, v2_model, tmp_path, "udp-detections"), course_file=course)
        code, d = daemon.run(cfg, log_dir=tmp_path / "log")
        t = truth(mock)
        sps = setpoints(mock)
        with MockControl(mock.control_port) as ctl:
            traj = ctl.trajectory()
    assert code == daemon.EXIT_OK, d.exit_reason
    assert [k for k, _ in d.gates_passed] == [0, 1]
    passes = forward_passes(t)
    assert set(passes) == {0, 1} and all(p["inside_opening"] for p in passes.values()), passes
    ticks = _flying_ticks(tmp_path / "log")
    yaw_sp = np.array([r["yaw_sp"] for r in ticks])
    # Rate-limited: at most 90 deg/s x 50 ms between consecutive setpoints.
    assert np.max(np.abs(np.diff(yaw_sp))) <= 4.5 + 1e-9
    # Turned to face gate 1 (right, ~+14 deg) and then gate 2 (left, ~-27 deg from gate 1).
    assert yaw_sp.max() > 8.0 and yaw_sp.min() < -15.0
    # The vehicle got the yaw: the setpoints the mock received carry it, and it turned.
    got = [math.degrees(sp["yaw_rad"]) for sp in sps if math.isfinite(sp.get("yaw_rad", math.nan))]
    assert max(got) > 8.0 and min(got) < -15.0
    true_yaw = np.degrees([row["yaw_rad"] for row in traj])
    assert true_yaw.max() > 8.0 and true_yaw.min() < -15.0
    # The zero velocity of the finish keeps the last yaw sent (stopping does not turn north).
    last = sps[-1]
    assert (last["vx_m_s"], last["vy_m_s"], last["vz_m_s"]) == (0.0, 0.0, 0.0)
    assert math.degrees(last["yaw_rad"]) == pytest.approx(yaw_sp[-1], abs=1e-4)
    # The log replays bit for bit, yaw included.
    r = flightlog.replay(tmp_path / "log")
    assert r["ticks"] > 50 and r["mismatches"] == 0, r


def test_the_vehicle_s_mpc_yawrauto_max_lowers_the_yaw_rate(tmp_path: Path, v2_model: Path) -> None:
    """A vehicle set to 45 deg/s (flown with --force: the file says 90): the yaw rule turns at 45."""
    course = _offset_course(tmp_path / "offset.toml")
    params = tmp_path / "slow_yaw.params"
    text = (Path(__file__).resolve().parents[2] / "firmware_params" / "kfrl.params").read_text()
    assert "MPC_YAWRAUTO_MAX\t90.0" in text
    params.write_text(text.replace("MPC_YAWRAUTO_MAX\t90.0", "MPC_YAWRAUTO_MAX\t45.0"))
    with running_mock(tmp_path / "mock", seed=6, camera="detections",
                      extra=["--course", str(course), "--params", str(params)]) as mock:
        cfg = replace(config_for(mock, v2_model, tmp_path, "udp-detections"), course_file=course)
        code, d = daemon.run(cfg, log_dir=tmp_path / "log", force=True)
    assert code == daemon.EXIT_OK, d.exit_reason
    assert [k for k, _ in d.gates_passed] == [0, 1]
    _, records = flightlog.read_log(tmp_path / "log")
    ev = [r for r in records if r.get("event") == "yaw_rate"]
    assert len(ev) == 1 and ev[0]["vehicle_deg_s"] == 45.0
    assert ev[0]["yaw_rate_max_rad_s"] == pytest.approx(math.radians(45.0))
    yaw_sp = np.array([r["yaw_sp"] for r in _flying_ticks(tmp_path / "log")])
    steps = np.abs(np.diff(yaw_sp))
    assert steps.max() <= 2.25 + 1e-9 and steps.max() > 2.0  # 45 deg/s x 50 ms, and it was used
    assert flightlog.replay(tmp_path / "log")["mismatches"] == 0


def test_v2_pursuit_flies_the_slalom(tmp_path: Path, v2_model: Path) -> None:
    slalom = Path(str(resources.files("onboard.data").joinpath("courses", "slalom.toml")))
    with running_mock(tmp_path / "mock", seed=7, camera="frames",
                      extra=["--course", str(slalom)]) as mock:
        cfg = replace(config_for(mock, v2_model, tmp_path, "udp-frames"), course_file=slalom)
        cfg = replace(cfg, timeouts=replace(cfg.timeouts, flight_s=40.0))
        code, d = daemon.run(cfg, log_dir=tmp_path / "log")
        t = truth(mock)
    assert code == daemon.EXIT_OK, d.exit_reason
    assert [k for k, _ in d.gates_passed] == [0, 1, 2, 3, 4]
    passes = forward_passes(t)
    assert set(passes) == {0, 1, 2, 3, 4}, passes
    assert not t["collisions"], t["collisions"]
    assert flightlog.replay(tmp_path / "log")["mismatches"] == 0

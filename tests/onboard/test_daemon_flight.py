"""Full flights of the daemon (in this process, real MAVSDK) against the mock PX4 subprocess."""

from __future__ import annotations

import threading
import time
from dataclasses import replace
from pathlib import Path

import pytest

from onboard import daemon, flightlog
from sitl.control import MockControl

from ._daemon_support import (
    config_for,
    forward_passes,
    models,
    running_mock,
    setpoints,
    truth,
    velocity_setpoints_finite,
    wait_for,
)

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]


@pytest.fixture(scope="module")
def model_paths(tmp_path_factory) -> dict[str, Path]:
    pytest.importorskip("onnx")
    return models(tmp_path_factory.mktemp("models"))


@pytest.mark.parametrize(("camera", "source"), [("frames", "udp-frames"),
                                                ("detections", "udp-detections")])
def test_flight_through_two_swinging_gates(tmp_path: Path, model_paths, camera, source) -> None:
    with running_mock(tmp_path / "mock", seed=11, camera=camera) as mock:
        cfg = config_for(mock, model_paths["pursuit"], tmp_path, source)
        code, d = daemon.run(cfg, log_dir=tmp_path / "log")
        t = truth(mock)
        sps = setpoints(mock)
    assert code == daemon.EXIT_OK, d.exit_reason
    assert [k for k, _ in d.gates_passed] == [0, 1]
    passes = forward_passes(t)
    assert set(passes) == {0, 1}
    for p in passes.values():
        assert p["inside_opening"], p  # through the opening, not the frame
    assert velocity_setpoints_finite(sps) and len(sps) > 50
    assert t["mode_changes"][-1]["to"] == "HOLD"
    # The log replays to the same setpoints, bit for bit.
    res = flightlog.replay(tmp_path / "log")
    assert res["ticks"] > 100 and res["mismatches"] == 0
    summary = d.summary(code)
    assert summary["frames"] > 50 and summary["detections"] > 50


def test_nan_policy_never_reaches_the_vehicle(tmp_path: Path, model_paths) -> None:
    with running_mock(tmp_path / "mock", seed=2, camera="detections") as mock:
        cfg = config_for(mock, model_paths["nan"], tmp_path, "udp-detections")
        code, d = daemon.run(cfg, log_dir=tmp_path / "log")
        sps = setpoints(mock)
        t = truth(mock)
    assert code == daemon.EXIT_FAILSAFE
    assert d.exit_reason == "hold:policy_nonfinite"
    assert velocity_setpoints_finite(sps)
    assert all(sp["vx_m_s"] == sp["vy_m_s"] == sp["vz_m_s"] == 0.0 for sp in sps)
    assert d.pipeline.safety.nonfinite_total >= cfg.limits.max_nonfinite_actions
    assert t["mode_changes"][-1]["to"] == "HOLD"


def test_parameter_mismatch_refuses_to_arm(tmp_path: Path, model_paths) -> None:
    with running_mock(tmp_path / "mock", camera="detections") as mock:
        with MockControl(mock.control_port) as ctl:
            ctl.set_param("MPC_XY_VEL_MAX", 12.0)
            ctl.set_param("COM_OBL_RC_ACT", 0)
        cfg = config_for(mock, model_paths["pursuit"], tmp_path, "udp-detections")
        code, d = daemon.run(cfg, log_dir=tmp_path / "log")
        t = truth(mock)
    assert code == daemon.EXIT_PARAMS
    assert "MPC_XY_VEL_MAX: expected 5.0, found 12.0" in d.exit_reason
    assert "COM_OBL_RC_ACT: expected 5, found 0" in d.exit_reason
    assert not any(e["kind"] == "armed" for e in t["events"])
    assert t["setpoints_received"] == 0


def test_no_gate_in_view_never_arms(tmp_path: Path, model_paths) -> None:
    with running_mock(tmp_path / "mock", camera="off") as mock:  # F7
        cfg = config_for(mock, model_paths["pursuit"], tmp_path, "udp-detections")
        cfg = replace(cfg, timeouts=replace(cfg.timeouts, track_wait_s=1.5))
        code, _ = daemon.run(cfg, log_dir=tmp_path / "log")
        t = truth(mock)
    assert code == daemon.EXIT_NO_TRACK
    assert t["setpoints_received"] == 0
    assert all(m["to"] != "TAKEOFF" for m in t["mode_changes"])


def test_operator_takeover_stops_commanding_for_good(tmp_path: Path, model_paths) -> None:
    with running_mock(tmp_path / "mock", seed=5, camera="detections") as mock:
        cfg = config_for(mock, model_paths["pursuit"], tmp_path, "udp-detections")
        took_over: dict[str, float] = {}

        def operator() -> None:
            with MockControl(mock.control_port) as ctl:
                wait_for(lambda: ctl.status()["mode"] == "OFFBOARD", 30.0, "offboard")
                time.sleep(1.0)
                took_over["t"] = ctl.status()["time_s"]
                ctl.set_mode("POSCTL")

        th = threading.Thread(target=operator, daemon=True)
        th.start()
        code, _ = daemon.run(cfg, log_dir=tmp_path / "log")
        th.join(timeout=5)
        time.sleep(1.0)  # anything the daemon might still send would arrive by now
        t = truth(mock)
    assert code == daemon.EXIT_TAKEOVER
    t_op = took_over["t"]
    later = [m for m in t["mode_changes"] if m["t_s"] > t_op]
    assert later and later[0]["to"] == "POSCTL" and later[0]["reason"] == "operator"
    assert all(m["reason"] != "command" for m in later), later  # never asked for a mode again
    # Exit happened within about a second of the takeover (one heartbeat + a tick).
    finish = [r for r in flightlog.read_log(tmp_path / "log")[1] if r.get("event") == "finish"]
    assert finish and finish[0]["outcome"] == "takeover"
    assert finish[0]["t"] - t_op < 1.5


def test_link_loss_is_detected_and_offboard_never_resumed(tmp_path: Path, model_paths) -> None:
    with running_mock(tmp_path / "mock", seed=8, camera="detections") as mock:
        cfg = config_for(mock, model_paths["pursuit"], tmp_path, "udp-detections")
        cfg = replace(cfg, timeouts=replace(cfg.timeouts, mode_s=2.0))
        dropped: dict[str, float] = {}

        def cut_link() -> None:
            with MockControl(mock.control_port) as ctl:
                wait_for(lambda: ctl.status()["mode"] == "OFFBOARD", 30.0, "offboard")
                time.sleep(0.5)
                dropped["t"] = ctl.status()["time_s"]
                ctl.drop_all(True)
                time.sleep(5.0)
                ctl.drop_all(False)  # the link comes back: nobody may resume offboard

        th = threading.Thread(target=cut_link, daemon=True)
        th.start()
        code, d = daemon.run(cfg, log_dir=tmp_path / "log")
        th.join(timeout=10)
        time.sleep(1.0)
        t = truth(mock)
    assert code == daemon.EXIT_FAILSAFE and d.exit_reason == "link_lost"
    finish = [r for r in flightlog.read_log(tmp_path / "log")[1] if r.get("event") == "finish"]
    assert finish[0]["t"] - dropped["t"] <= 3.5  # F1: detected within 3 s (+ one tick)
    later = [m for m in t["mode_changes"] if m["t_s"] > dropped["t"]]
    assert all(m["to"] != "OFFBOARD" for m in later)

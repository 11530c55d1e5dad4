"""Full flights of the daemon (in this process, real MAVSDK) against the mock PX4 subprocess."""

from __future__ import annotations

import gc
import time
from dataclasses import replace
from pathlib import Path

import pytest

from onboard import daemon, flightlog
from sitl.control import MockControl

from ._daemon_support import (
    DEFAULT_WATCHDOG_PERIODS,
    config_for,
    forward_passes,
    models,
    running_mock,
    setpoints,
    truth,
    velocity_setpoints_finite,
)

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]


@pytest.fixture(scope="module")
def model_paths(tmp_path_factory) -> dict[str, Path]:
    pytest.importorskip("onnx")
    return models(tmp_path_factory.mktemp("models"))


BUNDLED = Path(__file__).resolve().parents[2] / "onboard" / "data" / "policy.onnx"


# The bundled policy (trained on the pendulum EKF) on both camera paths, and the CV pursuit
# baseline: each flight must replay bit for bit from its log, whatever the tracker.
@pytest.mark.parametrize(("camera", "source", "model"), [
    ("frames", "udp-frames", "bundled"),
    ("detections", "udp-detections", "bundled"),
    ("detections", "udp-detections", "pursuit"),
])
def test_flight_through_two_swinging_gates(tmp_path: Path, model_paths, camera, source,
                                           model) -> None:
    path = BUNDLED if model == "bundled" else model_paths[model]
    with running_mock(tmp_path / "mock", seed=11, camera=camera) as mock:
        cfg = config_for(mock, path, tmp_path, source)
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
    assert d.setup.pipeline.tracker_kind == ("pendulum_ekf" if model == "bundled" else "cv")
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
    assert any(sp["vx_m_s"] > 0.0 for sp in sps)  # it flew towards gate 1 first
    assert sps[-1]["vx_m_s"] == sps[-1]["vy_m_s"] == sps[-1]["vz_m_s"] == 0.0
    assert d.setup.pipeline.safety.nonfinite_total >= cfg.limits.max_nonfinite_actions
    assert t["mode_changes"][-1]["to"] == "HOLD"


def test_nan_everywhere_policy_never_arms(tmp_path: Path, model_paths) -> None:
    with running_mock(tmp_path / "mock", seed=2, camera="detections") as mock:
        cfg = config_for(mock, model_paths["nan_always"], tmp_path, "udp-detections")
        code, d = daemon.run(cfg, log_dir=tmp_path / "log")
        t = truth(mock)
    assert code == daemon.EXIT_CONFIG and "self-test" in d.exit_reason
    assert not any(e["kind"] == "armed" for e in t["events"])
    assert t["setpoints_received"] == 0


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


def test_a_full_collection_due_in_the_host_process_runs_before_offboard(tmp_path: Path,
                                                                         model_paths) -> None:
    """The CI failure this guards against: inside the test suite a full collection, due after
    the earlier tests, fell mid-flight, stalled the loop for 136 ms and tripped the watchdog.
    Here the host makes one due while the vehicle climbs (4 M containers that survived the
    young generations), then allocates right after offboard, which is what sets a due full
    collection off. The daemon must have run it before offboard, never in flight.

    The host times every collection itself (its own ``gc.callbacks``), so the test does not
    rest on the daemon's account of its collections, nor on the watchdog staying quiet for a
    whole flight: this machine has paused for up to 175 ms for reasons of its own."""
    ballast: list[list[int]] = []
    thresholds = gc.get_threshold()
    in_flight = False
    started_s: dict[str, float] = {}
    in_flight_collections: list[tuple[int, float]] = []  # (generation, duration in ms)

    def timing(phase: str, info: dict) -> None:
        if phase == "start":
            started_s["t"] = time.perf_counter()
        elif in_flight and "t" in started_s:
            in_flight_collections.append(
                (info["generation"], (time.perf_counter() - started_s["t"]) * 1e3))

    def progress(msg: str) -> None:
        nonlocal in_flight
        if msg.startswith("at take-off altitude"):
            gc.disable()
            ballast.extend([i] for i in range(4_000_000))
            gc.collect(1)  # into the oldest generation, counted as pending: a full pass is due
            gc.enable()
        elif msg == "offboard":
            in_flight = True
            gc.set_threshold(100, 2, 2)
            ballast.extend([i] for i in range(2_000))  # young collections, then the due one
        elif in_flight and not msg.startswith("gate "):
            in_flight = False  # the first word after the gates ends the flight

    gc.callbacks.append(timing)
    try:
        with running_mock(tmp_path / "mock", seed=11, camera="detections") as mock:
            cfg = config_for(mock, model_paths["pursuit"], tmp_path, "udp-detections")
            code, d = daemon.run(cfg, log_dir=tmp_path / "log", progress=progress)
            sps = setpoints(mock)
    finally:
        gc.callbacks.remove(timing)
        gc.set_threshold(*thresholds)
    assert len(ballast) == 4_002_000
    assert code == daemon.EXIT_OK, d.exit_reason
    assert [k for k, _ in d.gates_passed] == [0, 1]
    assert velocity_setpoints_finite(sps)
    g = d.summary(code)["gc"]
    assert g["frozen_objects"] >= 4_000_000  # the host's heap was frozen for the flight...
    assert gc.get_freeze_count() == 0  # ...and handed back after it
    # The allocations did set collections off in flight, and every one was short: the due full
    # pass had run before offboard (with FlightGc.begin emptied it ran here, and took 0.3 s).
    assert in_flight_collections
    limit_ms = DEFAULT_WATCHDOG_PERIODS * d.period_s * 1e3  # what the product flies with
    assert max(ms for _, ms in in_flight_collections) < 0.1 * limit_ms, in_flight_collections
    # The premise: a full pass over this heap is longer than the product's watchdog limit.
    assert g["collect_before_offboard_ms"] > limit_ms

"""Faults in flight (operator takeover, link loss), the daemon in this process, real MAVSDK,
the mock PX4 as a subprocess."""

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
    models,
    running_mock,
    truth,
    wait_for,
)

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]


@pytest.fixture(scope="module")
def model_paths(tmp_path_factory) -> dict[str, Path]:
    pytest.importorskip("onnx")
    return models(tmp_path_factory.mktemp("models"))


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
    assert code == daemon.EXIT_FAILSAFE
    assert d.exit_reason in ("link_lost", "heartbeat_lost")  # whichever 3 s timer fires first
    finish = [r for r in flightlog.read_log(tmp_path / "log")[1] if r.get("event") == "finish"]
    assert finish[0]["t"] - dropped["t"] <= 3.5  # F1: detected within 3 s (+ one tick)
    later = [m for m in t["mode_changes"] if m["t_s"] > dropped["t"]]
    assert all(m["to"] != "OFFBOARD" for m in later)


def test_heartbeat_loss_with_data_flowing_ends_the_flight(tmp_path: Path, model_paths) -> None:
    with running_mock(tmp_path / "mock", seed=9, camera="detections") as mock:
        cfg = config_for(mock, model_paths["pursuit"], tmp_path, "udp-detections")
        cfg = replace(cfg, timeouts=replace(cfg.timeouts, mode_s=2.0))
        dropped: dict[str, float] = {}

        def drop_heartbeats() -> None:
            with MockControl(mock.control_port) as ctl:
                wait_for(lambda: ctl.status()["mode"] == "OFFBOARD", 30.0, "offboard")
                time.sleep(0.3)
                dropped["t"] = ctl.status()["time_s"]
                ctl.drop_heartbeats(True)

        th = threading.Thread(target=drop_heartbeats, daemon=True)
        th.start()
        code, d = daemon.run(cfg, log_dir=tmp_path / "log")
        th.join(timeout=10)
        t = truth(mock)
    assert code == daemon.EXIT_FAILSAFE and d.exit_reason == "heartbeat_lost"  # F2
    finish = [r for r in flightlog.read_log(tmp_path / "log")[1] if r.get("event") == "finish"]
    assert finish[0]["t"] - dropped["t"] <= 4.5  # MAVSDK's 3 s heartbeat timeout + a tick
    later = [m for m in t["mode_changes"] if m["t_s"] > dropped["t"]]
    assert all(m["to"] != "OFFBOARD" for m in later)

"""F1 (full link loss) and F2 (heartbeats lost, data still flowing), moved here from
tests/onboard/test_daemon_faults.py and extended with the setpoint checks."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from onboard import daemon

from ._flight import assert_setpoints_safe, fly, wait_offboard

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]


def test_F01_full_link_loss(tmp_path: Path, model_paths, caplog) -> None:
    def cut_link(_mock, ctl, marks) -> None:
        wait_offboard(ctl)
        time.sleep(0.5)
        marks["cut"] = ctl.status()["time_s"]
        ctl.drop_all(True)
        time.sleep(5.0)
        marks["back"] = ctl.status()["time_s"]
        ctl.drop_all(False)  # the link comes back: nobody may resume offboard
        time.sleep(1.5)

    f = fly(tmp_path, model_paths["pursuit"], seed=8, fault=cut_link)
    assert f.code == daemon.EXIT_FAILSAFE
    assert f.daemon.exit_reason in ("link_lost", "heartbeat_lost")  # whichever 3 s timer first
    finish = f.events("finish")
    assert finish[0]["t"] - f.marks["cut"] <= 3.5  # detected within 3 s (+ one tick)
    assert not f.offboard_requests_after(f.marks["cut"])  # never resumed, also after "back"
    # Nothing at all from the policy after the link came back (MAVSDK's re-send stopped too).
    assert not [sp for sp in f.setpoints if sp["t_s"] > f.marks["back"] + 0.2]
    assert_setpoints_safe(f.setpoints)
    assert f.final_mode != "OFFBOARD"
    assert "flight ended by failsafe: " in caplog.text


def test_F02_heartbeat_lost_data_flowing(tmp_path: Path, model_paths, caplog) -> None:
    def drop_heartbeats(_mock, ctl, marks) -> None:
        wait_offboard(ctl)
        time.sleep(0.3)
        marks["cut"] = ctl.status()["time_s"]
        ctl.drop_heartbeats(True)

    f = fly(tmp_path, model_paths["pursuit"], seed=9, fault=drop_heartbeats)
    assert f.code == daemon.EXIT_FAILSAFE and f.daemon.exit_reason == "heartbeat_lost"
    finish = f.events("finish")
    assert finish[0]["t"] - f.marks["cut"] <= 4.5  # MAVSDK's 3 s heartbeat timeout + a tick
    assert not f.offboard_requests_after(f.marks["cut"])
    # The daemon stopped offboard (it can still reach PX4): Hold by command after the cut.
    hold = [m for m in f.modes_after(f.marks["cut"]) if m["to"] == "HOLD"]
    assert hold and hold[0]["reason"] == "command"
    assert_setpoints_safe(f.setpoints)
    assert "autopilot disconnected (no heartbeat)" in caplog.text
    assert "flight ended by failsafe: heartbeat_lost" in caplog.text

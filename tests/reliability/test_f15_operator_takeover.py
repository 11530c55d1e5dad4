"""F15: the operator switches away from OFFBOARD (moved from tests/onboard/test_daemon_faults)."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from onboard import daemon

from ._flight import assert_setpoints_safe, fly, wait_offboard

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]


def test_F15_operator_takeover(tmp_path: Path, model_paths, caplog) -> None:
    def operator(_mock, ctl, marks) -> None:
        wait_offboard(ctl)
        time.sleep(1.0)
        marks["takeover"] = ctl.status()["time_s"]
        ctl.set_mode("POSCTL")

    f = fly(tmp_path, model_paths["pursuit"], seed=5, fault=operator, settle_s=1.5)
    assert f.code == daemon.EXIT_TAKEOVER
    t_op = f.marks["takeover"]
    later = f.modes_after(t_op)
    assert later and later[0]["to"] == "POSCTL" and later[0]["reason"] == "operator"
    assert all(m["reason"] != "command" for m in later), later  # never asked for a mode again
    assert f.final_mode == "POSCTL"
    finish = f.events("finish")
    assert finish and finish[0]["outcome"] == "takeover"
    assert finish[0]["t"] - t_op < 1.5  # within one heartbeat (1 s) and a tick
    # No setpoint from our ticks after the takeover was noticed (MAVSDK's re-send of the last
    # value may continue until the instance closes; it is not a new command).
    after = [sp for sp in f.setpoints if sp["t_s"] > finish[0]["t"] + 0.1]
    assert len({(sp["vx_m_s"], sp["vy_m_s"], sp["vz_m_s"]) for sp in after}) <= 1
    assert_setpoints_safe(f.setpoints)
    assert "operator takeover" in caplog.text

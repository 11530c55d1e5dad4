"""F15: the operator switches away from OFFBOARD: the daemon stops commanding within one
heartbeat, never asks for a mode again, and its last word to MAVSDK is a zero velocity. So when
anyone switches back to Offboard afterwards (here the test, through the mock, while the last
setpoint is still younger than COM_OF_LOSS_T, as PX4 requires), the vehicle holds position
instead of flying a stale command."""

from __future__ import annotations

import math
import time
from pathlib import Path

import pytest

from onboard import daemon

from ._flight import assert_setpoints_safe, fly, is_zero, wait_offboard

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]

QUIET_S = 0.1  # no setpoint for this long: the daemon has said its last word


def _speed(row: dict) -> float:
    return math.sqrt(row["vx_m_s"] ** 2 + row["vy_m_s"] ** 2 + row["vz_m_s"] ** 2)


def test_F15_operator_takeover(tmp_path: Path, model_paths, caplog) -> None:
    window: list[dict] = []

    def operator(_mock, ctl, marks) -> None:
        wait_offboard(ctl)
        time.sleep(1.0)
        marks["takeover"] = ctl.status()["time_s"]
        ctl.set_mode("POSCTL")
        t_end = time.monotonic() + 5.0
        while time.monotonic() < t_end:
            age = ctl.status()["last_setpoint_age_s"]
            if age is not None and age > QUIET_S:
                break
            time.sleep(0.01)
        ctl.set_mode("OFFBOARD")  # anyone switches back while PX4 would still accept it
        marks["back"] = ctl.status()["time_s"]
        time.sleep(1.0)  # flies whatever the last setpoint says, until offboard loss holds
        window.extend(r for r in ctl.trajectory(since_s=marks["back"])
                      if r["mode"] == "OFFBOARD")

    f = fly(tmp_path, model_paths["pursuit"], seed=5, fault=operator, settle_s=0.5)
    assert f.code == daemon.EXIT_TAKEOVER
    t_op = f.marks["takeover"]
    later = f.modes_after(t_op)
    assert later and later[0]["to"] == "POSCTL" and later[0]["reason"] == "operator"
    assert all(m["reason"] != "command" for m in later), later  # never asked for a mode again
    finish = f.events("finish")
    assert finish and finish[0]["outcome"] == "takeover"
    assert finish[0]["t"] - t_op < 1.5  # within one heartbeat (1 s) and a tick
    # What it commanded before: a real velocity, which a stale re-send would keep flying.
    before = [sp for sp in f.setpoints if sp["t_s"] < t_op and not is_zero(sp)]
    assert before and _speed(before[-1]) >= 1.0
    # The last word is zero: from a tick after the finish on, only zeros reach the vehicle.
    assert is_zero(f.setpoints[-1]), f.setpoints[-1]
    assert all(is_zero(sp) for sp in f.setpoints if sp["t_s"] > finish[0]["t"] + 0.06)
    # Switched back to Offboard: it holds (slows down) instead of flying the old command.
    assert len(window) >= 8, f"only {len(window)} samples in OFFBOARD after the switch back"
    v0, v1 = _speed(window[0]), _speed(window[-1])
    assert v1 <= max(0.25, 0.8 * v0), f"speed {v0:.2f} -> {v1:.2f} m/s: a stale command"
    assert_setpoints_safe(f.setpoints)
    assert "operator takeover" in caplog.text

"""F18: SIGINT / SIGTERM mid-flight -> Hold (or Land, by config), wait for the mode, flush the
log, exit 0. The daemon runs in this (main) thread; the signal comes from the fault thread."""

from __future__ import annotations

import json
import os
import signal
import time
from dataclasses import replace
from pathlib import Path

import pytest

from onboard import daemon, flightlog

from ._flight import assert_setpoints_safe, fly, wait_offboard

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]


@pytest.mark.parametrize(("sig", "action", "mode"), [(signal.SIGINT, "hold", "HOLD"),
                                                     (signal.SIGTERM, "land", "LAND")])
def test_F18_signal_mid_flight(tmp_path: Path, model_paths, caplog, sig, action, mode) -> None:
    def send(_mock, ctl, marks) -> None:
        wait_offboard(ctl)
        time.sleep(1.0)
        marks["sig"] = ctl.status()["time_s"]
        os.kill(os.getpid(), sig)

    f = fly(tmp_path, model_paths["pursuit"], seed=4, fault=send,
            tweak=lambda c: replace(c, plan=replace(c.plan, on_signal=action)))
    assert f.code == daemon.EXIT_OK
    t_sig = f.marks["sig"]
    later = f.modes_after(t_sig)
    assert later and later[0]["to"] == mode and later[0]["reason"] == "command"
    assert later[0]["t_s"] - t_sig < 1.0
    assert not f.offboard_requests_after(t_sig)
    # It waited for the mode: the vehicle ends in it (Land: on the ground, disarmed).
    assert f.final_mode == mode
    assert f.truth["final"]["armed"] is (action == "hold")
    records = f.records()
    finish = [r for r in records if r.get("event") == "finish"]
    assert finish and finish[0]["outcome"] == "signal"
    last_fly = max(r["t"] for r in records if r.get("kind") == "tick" and r["phase"] == "fly")
    assert last_fly >= t_sig - 0.1  # flushed up to the signal
    summary = json.loads((f.log_dir / flightlog.SUMMARY_NAME).read_text())
    assert summary["exit_code"] == 0
    assert_setpoints_safe(f.setpoints)
    assert f"{sig.name} received" in caplog.text

"""F4 (short detection dropout: the filter coasts) and F5 (long dropout: zero, then Hold),
injected with the mock's camera blackout."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from onboard import daemon

from ._flight import assert_setpoints_safe, fly, is_zero, wait_offboard

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]

SHORT_S = 0.3  # < failsafe.coast_s (0.6 s)


def test_F04_short_detection_dropout(tmp_path: Path, model_paths) -> None:
    def blackout(_mock, ctl, marks) -> None:
        wait_offboard(ctl)
        time.sleep(1.0)
        marks["off"] = ctl.status()["time_s"]
        ctl.camera_blackout(True)
        time.sleep(SHORT_S)
        ctl.camera_blackout(False)
        marks["on"] = ctl.status()["time_s"]

    f = fly(tmp_path, model_paths["pursuit"], seed=3, fault=blackout)
    assert f.code == daemon.EXIT_OK and f.daemon.exit_reason == "done"
    assert len(f.daemon.gates_passed) == 2
    fly_ticks = [r for r in f.records() if r.get("kind") == "tick" and r["phase"] == "fly"]
    gap = [r for r in fly_ticks if f.marks["off"] + 0.1 < r["t"] < f.marks["on"]]
    assert gap and all(r["coast"] for r in gap)  # the log marks coasting
    assert all(not r["hold"] and r["reason"] != "detection_stale" for r in fly_ticks)
    # The prediction is flown, not a zero: the vehicle keeps moving through the dropout.
    assert any(max(abs(v) for v in r["sp"]) > 0.5 for r in gap)
    assert f.daemon.counters.coasting_ticks >= len(gap)
    assert_setpoints_safe(f.setpoints)


def test_F05_long_detection_dropout(tmp_path: Path, model_paths, caplog) -> None:
    def blackout(_mock, ctl, marks) -> None:
        wait_offboard(ctl)
        time.sleep(1.0)
        marks["off"] = ctl.status()["time_s"]
        ctl.camera_blackout(True)

    f = fly(tmp_path, model_paths["pursuit"], seed=3, fault=blackout, settle_s=1.0)
    assert f.code == daemon.EXIT_FAILSAFE and f.daemon.exit_reason == "hold:detection_lost"
    cfg = f.daemon.cfg.failsafe
    t_off = f.marks["off"]
    finish = f.events("finish")[0]
    assert finish["t"] - t_off <= cfg.coast_s + cfg.lost_zero_s + 0.2
    stale = [r for r in f.records() if r.get("kind") == "tick" and r["reason"] ==
             "detection_stale"]
    assert stale and all(r["sp"] == [0.0, 0.0, 0.0] for r in stale)  # zero before the Hold
    # At the vehicle: after coast_s (+ the last frame's age and a tick) only zeros arrive.
    late = [sp for sp in f.setpoints if sp["t_s"] > t_off + cfg.coast_s + 0.15]
    assert late and all(is_zero(sp) for sp in late)
    hold = [m for m in f.modes_after(t_off) if m["to"] == "HOLD"]
    assert hold and hold[0]["reason"] == "command"
    assert not f.offboard_requests_after(t_off)  # no re-entry without an operator
    assert f.final_mode == "HOLD"
    assert_setpoints_safe(f.setpoints)
    assert "flight ended by failsafe: hold:detection_lost" in caplog.text

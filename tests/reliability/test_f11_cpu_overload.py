"""F11: CPU overload. A flight while two busy-loop processes load both cores: the setpoint
interval at the mock stays within target (p99 deviation from the 50 ms period <= 10 ms; the
mock gets priority, it stands in for PX4 on its own MCU), or the daemon ends the flight in Hold
and says why. Sustained deadline misses or late ticks lead to Hold."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from onboard import daemon
from onboard.contract import DT_S

from ._flight import (
    assert_setpoints_safe,
    burners,
    fly,
    prioritise,
    stop_burners,
    tick_intervals_ms,
    wait_offboard,
)

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]

P99_DEVIATION_TARGET_MS = 10.0  # at the daemon's 20 Hz tick (contract.DT_S)
OVERLOAD_OUTCOMES = ("hold:deadline_misses", "hold:late_ticks", "watchdog")


@pytest.mark.slow  # loads both cores for a whole flight
def test_F11_cpu_overload(tmp_path: Path, model_paths, caplog) -> None:
    procs = burners(2)
    try:
        f = fly(tmp_path, model_paths["pursuit"], seed=3,
                before=lambda mock, _ctl: prioritise(mock.proc.pid))
    finally:
        stop_burners(procs)
    begin, finish = f.events("begin_flight")[0], f.events("finish")[0]
    iv = np.asarray(tick_intervals_ms(f.setpoints, begin["t"] + 0.2, finish["t"]))
    iv = iv[iv < 500]
    dev_p99 = float(np.percentile(np.abs(iv - DT_S * 1e3), 99))
    summary = f.daemon.summary(f.code)
    assert summary["deadline_misses"] == f.daemon.counters.deadline_misses  # counted
    assert summary["late_ticks"] == f.daemon.counters.late_ticks
    assert summary["latency"]["late_ms"]["p99"] >= 0.0
    if f.code == daemon.EXIT_OK:
        assert f.daemon.exit_reason == "done" and len(iv) > 40
        assert dev_p99 <= P99_DEVIATION_TARGET_MS, f"p99 deviation {dev_p99:.1f} ms"
    else:  # overloaded beyond what we accept: Hold, and the log line says why
        assert f.code == daemon.EXIT_FAILSAFE and f.daemon.exit_reason in OVERLOAD_OUTCOMES
        assert f"flight ended by failsafe: {f.daemon.exit_reason}" in caplog.text
        assert f.final_mode == "HOLD"
    assert_setpoints_safe(f.setpoints)


@pytest.mark.parametrize(("max_misses", "outcome", "limit_field"), [
    (None, "hold:deadline_misses", "max_deadline_misses"),
    (1000, "hold:late_ticks", "max_late_ticks"),
])
def test_F11_sustained_misses_hold(tmp_path: Path, model_paths, monkeypatch, caplog,
                                   max_misses, outcome, limit_field) -> None:
    """Every tick from 1 s into the flight takes 60 ms (> the 50 ms period, < the watchdog's
    100 ms): each deadline is missed and each tick wakes late; ``limits.max_deadline_misses``
    in a row -> Hold, or (with that limit out of the way) ``limits.max_late_ticks``."""
    real = daemon.Daemon._maybe_stall

    def slow(self, now: float) -> None:
        real(self, now)
        if self.phase == "fly" and self.flight_t0_s is not None and now - self.flight_t0_s > 1.0:
            time.sleep(0.06)

    monkeypatch.setattr(daemon.Daemon, "_maybe_stall", slow)

    def note(_mock, ctl, marks) -> None:
        marks["offboard"] = wait_offboard(ctl)

    def tweak(c):
        if max_misses is None:
            return c
        return replace(c, limits=replace(c.limits, max_deadline_misses=max_misses))

    f = fly(tmp_path, model_paths["pursuit"], seed=3, fault=note, tweak=tweak)
    assert f.code == daemon.EXIT_FAILSAFE and f.daemon.exit_reason == outcome
    limit = getattr(f.daemon.cfg.limits, limit_field)
    assert f.daemon.counters.deadline_misses >= min(limit, 10)
    assert f.daemon.counters.late_ticks >= (limit if outcome == "hold:late_ticks" else 1)
    assert not f.daemon.watchdog.tripped
    begin, finish = f.events("begin_flight")[0], f.events("finish")[0]
    assert finish["t"] - begin["t"] <= 1.0 + (limit + 2) * 0.06 + 0.1
    assert f.final_mode == "HOLD" and not f.offboard_requests_after(f.marks["offboard"])
    assert_setpoints_safe(f.setpoints)
    assert f"flight ended by failsafe: {outcome}" in caplog.text

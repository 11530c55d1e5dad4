"""F11: CPU overload. A flight while two busy-loop processes load both cores: the daemon either
completes it or ends it in Hold and says why (``hold:deadline_misses``, ``hold:late_ticks`` or
``watchdog``); every setpoint it sent is safe. With ``limits.realtime_priority`` the same, under
SCHED_FIFO, at 20 Hz and at 50 Hz (the pursuit policy through ``Daemon(control_period_s=0.02)``:
a trained policy is pinned to the contract's 20 Hz).

The timing bars (setpoint interval p99 deviation at the mock, the tick duration p99) are the
load benchmark's, ``tests/benchmarks/cpu_load_flight.py``, which prints them per flight; the
numbers are in docs/safety.md. Here: every late or missed tick the flight log shows was
counted, sustained misses or late ticks lead to Hold, and a stall before a tick causes no
burst (the rule itself is ``tests/onboard/test_schedule.py``'s, on a fake clock)."""

from __future__ import annotations

import threading
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from onboard import control, daemon
from onboard.contract import DT_S
from onboard.control import ControlLoop
from onboard.schedule import sleep_until

from tests.onboard._daemon_support import with_product_watchdog

from ._flight import (
    assert_setpoints_safe,
    burners,
    fly,
    stop_burners,
    tick_intervals_ms,
    wait_offboard,
)

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]

REALTIME_PRIORITY = 20
OVERLOAD_OUTCOMES = ("hold:deadline_misses", "hold:late_ticks", "watchdog")


def _loaded_flight(tmp_path: Path, model: Path, period_s: float = DT_S,
                   realtime_priority: int = 0):
    def tweak(c):
        # The product's watchdog (2 periods), as the load benchmark flies: a stall that long
        # under load, or a pause of this VM (up to 175 ms seen), must end in Hold, which is an
        # outcome this test accepts, not in a late setpoint that the p99 then carries.
        c = with_product_watchdog(c)
        return replace(c, limits=replace(c.limits, realtime_priority=realtime_priority))

    procs = burners(2)
    try:
        f = fly(tmp_path, model, seed=3, tweak=tweak,
                control_period_s=None if period_s == DT_S else period_s)
    finally:
        stop_burners(procs)
    begin, finish = f.events("begin_flight")[0], f.events("finish")[0]
    return f, np.asarray(tick_intervals_ms(f.setpoints, begin["t"] + 0.2, finish["t"]))


def assert_lateness_counted(f) -> None:
    """Every tick the log shows later than a period plus ``limits.late_tick_ms`` after the one
    before was counted, as a late tick or a missed deadline. (A tick on time for its slot is at
    most ``late_tick_ms`` past a deadline one period after the previous tick's own deadline, and
    no tick runs before its deadline; so a longer interval means the slot woke late, or a
    deadline was missed or skipped.) The counters cover the whole run, so they are at least
    what the flight's ticks show."""
    period_ms = f.daemon.period_s * 1e3
    t = np.asarray([r["t"] for r in f.records() if r.get("kind") == "tick" and r["phase"] == "fly"])
    long_ = int(np.sum(np.diff(t) * 1e3 > period_ms + f.daemon.cfg.limits.late_tick_ms + 0.01))
    c = f.daemon.counters
    assert c.late_ticks + c.deadline_misses >= long_, (
        f"{long_} long intervals, {c.late_ticks} late ticks + {c.deadline_misses} misses counted")


def _done_or_held_and_said_why(f, iv: np.ndarray, caplog, min_intervals: int) -> None:
    assert_lateness_counted(f)
    if f.code == daemon.EXIT_OK:
        assert f.daemon.exit_reason == "done" and len(iv) > min_intervals
        assert [k for k, _ in f.daemon.gates_passed] == [0, 1]
    else:  # overloaded beyond what we accept: Hold, and the log line says why
        assert f.code == daemon.EXIT_FAILSAFE and f.daemon.exit_reason in OVERLOAD_OUTCOMES
        assert f"flight ended by failsafe: {f.daemon.exit_reason}" in caplog.text
        assert f.final_mode == "HOLD"
    assert_setpoints_safe(f.setpoints)


@pytest.mark.slow  # loads both cores for a whole flight
def test_F11_cpu_overload(tmp_path: Path, model_paths, caplog) -> None:
    f, iv = _loaded_flight(tmp_path, model_paths["pursuit"])
    _done_or_held_and_said_why(f, iv, caplog, min_intervals=40)
    assert f.daemon.summary(f.code)["realtime_priority"] == 0


@pytest.mark.slow  # loads both cores for a whole flight
@pytest.mark.parametrize("rate_hz", [20, 50])
def test_F11_cpu_overload_realtime(tmp_path: Path, model_paths, caplog, rate_hz: int) -> None:
    """The daemon's loop thread under SCHED_FIFO (skipped where that is not permitted)."""
    f, iv = _loaded_flight(tmp_path, model_paths["pursuit"], 1.0 / rate_hz, REALTIME_PRIORITY)
    if f.daemon.realtime_priority != REALTIME_PRIORITY:
        assert "limits.realtime_priority = 20 not applied" in caplog.text
        pytest.skip("SCHED_FIFO not permitted here (needs root or CAP_SYS_NICE)")
    assert f.daemon.summary(f.code)["realtime_priority"] == REALTIME_PRIORITY
    _done_or_held_and_said_why(f, iv, caplog, min_intervals=40 * rate_hz // 20)


@pytest.mark.parametrize(("max_misses", "outcome", "limit_field"), [
    (None, "hold:deadline_misses", "max_deadline_misses"),
    (1000, "hold:late_ticks", "max_late_ticks"),
])
def test_F11_sustained_misses_hold(tmp_path: Path, model_paths, monkeypatch, caplog,
                                   max_misses, outcome, limit_field) -> None:
    """Every tick from 1 s into the flight takes 60 ms (> the 50 ms period, < the watchdog's
    100 ms): each deadline is missed and each tick wakes late; ``limits.max_deadline_misses``
    in a row -> Hold, or (with that limit out of the way) ``limits.max_late_ticks``."""
    real = ControlLoop.tick

    def slow(self: ControlLoop, now: float) -> None:
        if self.phase == "fly" and self.flight_t0_s is not None and now - self.flight_t0_s > 1.0:
            time.sleep(0.06)
        real(self, now)

    monkeypatch.setattr(ControlLoop, "tick", slow)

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
    assert_lateness_counted(f)
    begin, finish = f.events("begin_flight")[0], f.events("finish")[0]
    # Held within the streak's length (+0.2 s: room for one pause of this VM, up to 175 ms).
    assert finish["t"] - begin["t"] <= 1.0 + (limit + 2) * 0.06 + 0.1 + 0.2
    assert f.final_mode == "HOLD" and not f.offboard_requests_after(f.marks["offboard"])
    assert_setpoints_safe(f.setpoints)
    assert f"flight ended by failsafe: {outcome}" in caplog.text


@pytest.mark.parametrize("stall_periods", [1.3, 3.5])
def test_F11_a_stall_before_a_tick_does_not_cause_a_burst(tmp_path: Path, model_paths,
                                                          monkeypatch, stall_periods) -> None:
    """End to end: the wait before one deadline (``schedule.sleep_until``, as the control loop
    calls it) stalls once for 1.3 periods, or for 3.5 (a pause of this VM, 175 ms). The late
    tick is followed by the next deadline on the grid, never by a second tick at once. The
    watchdog is given 10 periods (room for the stall and a pause of the host)."""
    offboard = threading.Event()  # the mock is in OFFBOARD: seen from outside the daemon
    t_offboard: list[float] = []
    stalled: list[float] = []

    async def stall_once(deadline_s: float, wait_s: float, **kw: Any) -> None:
        await sleep_until(deadline_s, wait_s, **kw)
        if offboard.is_set() and not t_offboard:
            t_offboard.append(time.monotonic())
        if t_offboard and not stalled and time.monotonic() - t_offboard[0] > 1.0:
            stalled.append(time.monotonic())
            time.sleep(stall_periods * DT_S)  # blocks the loop, as the stall did

    def note(_mock, ctl, marks) -> None:
        marks["offboard"] = wait_offboard(ctl)
        offboard.set()

    def tweak(c):
        return replace(c, failsafe=replace(c.failsafe, watchdog_periods=10.0))

    monkeypatch.setattr(control, "sleep_until", stall_once)
    f = fly(tmp_path, model_paths["pursuit"], seed=5, fault=note, tweak=tweak)
    assert stalled, "the stall was never injected"
    assert f.code == daemon.EXIT_OK and not f.daemon.watchdog.tripped
    ticks = np.asarray([r["t"] for r in f.records()
                        if r.get("kind") == "tick" and r["phase"] == "fly"])
    iv = np.diff(ticks)
    k = int(np.argmax(ticks > stalled[0]))  # the late tick
    assert iv[k - 1] > (stall_periods - 0.1) * DT_S  # it did come late
    # The next tick waits for the grid; without the rule it came 0.9 ms later. (Checked on this
    # tick only: a pause of the host elsewhere in the flight can leave a short interval to the
    # next grid deadline, which is no burst.)
    assert iv[k] > 0.5 * DT_S, f"burst: {iv[k] * 1e3:.1f} ms between two ticks"
    assert f.daemon.counters.deadline_misses >= 1  # the skipped deadline is counted
    assert_setpoints_safe(f.setpoints)

"""The tick schedule on a fake clock: the grid, the skip-ahead and no-burst rules, lateness.

``_run`` plays the control loop's part (``ControlLoop.run``): it asks for the next slot, sleeps
to its deadline by moving the fake clock, ticks, and lets a test stall the loop at one deadline,
after the sleep and before the tick (how the burst was seen in a full test run: the loop stalled
on its way to a deadline, ticked late, then ticked again 0.7 ms later for the next deadline)."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from onboard.counters import Counters
from onboard.schedule import Slot, TickSchedule, sleep_until

P = 0.05  # the contract's 20 Hz
LATE_MS = 10.0


class FakeClock:
    def __init__(self, t_s: float = 100.0) -> None:
        self.t_s = t_s

    def __call__(self) -> float:
        return self.t_s


def _run(n_ticks: int, stall_at: int | None = None, stall_s: float = 0.0,
         tick_s: float = 0.0) -> tuple[list[float], Counters, list[Slot]]:
    """Tick times on the fake clock; ``stall_s`` of stall after the sleep before tick
    ``stall_at``; each tick takes ``tick_s``."""
    clock = FakeClock()
    c = Counters()
    s = TickSchedule(P, clock(), LATE_MS, c)
    ticks: list[float] = []
    slots: list[Slot] = []
    while len(ticks) < n_ticks:
        slot = s.next(clock())
        slots.append(slot)
        if slot.wait_s > 0.0:
            clock.t_s = slot.deadline_s  # the sleep (and spin) to the deadline
        elif not slot.run:
            continue
        if len(ticks) == stall_at:
            clock.t_s += stall_s
        s.ticked(slot, clock())
        ticks.append(clock())
        clock.t_s += tick_s
    return ticks, c, slots


def test_on_time_ticks_sit_on_the_grid() -> None:
    ticks, c, slots = _run(20)
    np.testing.assert_allclose(np.diff(ticks), P, rtol=0, atol=1e-9)
    assert ticks[0] == pytest.approx(100.0 + P)
    assert c.deadline_misses == c.late_ticks == c.miss_streak == 0
    assert all(s.run and s.wait_s == pytest.approx(P) for s in slots)
    assert c.late_ms == [0.0] * 20


@pytest.mark.parametrize("stall_periods", [1.3, 3.5])
def test_a_stall_before_a_tick_does_not_cause_a_burst(stall_periods: float) -> None:
    """1.3 periods: the next deadline is already past when the late tick ends; it is missed,
    counted, and skipped rather than run at once. 3.5 periods (a pause of the host): the grid
    is re-anchored at the late tick, and the deadline after it is skipped too."""
    ticks, c, slots = _run(12, stall_at=5, stall_s=stall_periods * P)
    iv = np.diff(ticks)
    assert iv[4] == pytest.approx(stall_periods * P + P)  # the late tick
    assert iv.min() > 0.5 * P, f"burst: {iv.min() * 1e3:.1f} ms between two ticks"
    assert c.deadline_misses == 1
    skipped = [s for s in slots if not s.run]
    assert len(skipped) == 1 and skipped[0].wait_s < 0.0
    assert c.late_ticks == 1 and c.late_ms[5] == pytest.approx(stall_periods * P * 1e3)
    if stall_periods > 1.0 + 1e-9 and stall_periods < 2.0:
        # The grid holds: the tick after the skipped deadline is back on it.
        assert (ticks[6] - ticks[0]) / P == pytest.approx(round((ticks[6] - ticks[0]) / P))
    if stall_periods > 2.0:  # re-anchored: one period after the late tick (skip + one wait)
        assert iv[5] == pytest.approx(P)


def test_a_long_tick_is_followed_at_once_when_the_previous_tick_is_long_past() -> None:
    """A tick that itself takes 1.3 periods: the next deadline is missed by 0.3 periods, and
    since the tick that ran long started 1.3 periods ago (no burst) it runs at once, late."""
    ticks, c, slots = _run(6, tick_s=1.3 * P)
    assert c.deadline_misses >= 2 and all(s.run for s in slots)
    assert np.diff(ticks).min() >= 1.3 * P - 1e-9
    assert c.late_streak >= 2 and c.miss_streak >= 2


def test_streaks_reset_on_an_on_time_tick() -> None:
    c = Counters()
    clock = FakeClock()
    s = TickSchedule(P, clock(), LATE_MS, c)
    slot = s.next(clock())
    clock.t_s = slot.deadline_s + 2.5 * P  # missed by more than a period before it ran
    slot = s.next(clock())
    assert slot.wait_s < 0.0 and slot.run
    s.ticked(slot, clock())
    assert (c.deadline_misses, c.miss_streak, c.late_ticks, c.late_streak) == (1, 1, 1, 1)
    slot = s.next(clock())  # re-anchored: one period from now
    assert slot.wait_s == pytest.approx(P)
    clock.t_s = slot.deadline_s + 0.004  # 4 ms late: under LATE_MS
    s.ticked(slot, clock())
    assert (c.deadline_misses, c.miss_streak, c.late_ticks, c.late_streak) == (1, 0, 1, 0)


def test_ticked_returns_the_interval_since_the_previous_tick() -> None:
    clock = FakeClock()
    s = TickSchedule(P, clock(), LATE_MS)
    slot = s.next(clock())
    clock.t_s = slot.deadline_s
    assert s.ticked(slot, clock()) is None
    slot = s.next(clock())
    clock.t_s = slot.deadline_s + 0.002
    assert s.ticked(slot, clock()) == pytest.approx(P + 0.002)


def test_period_must_be_positive() -> None:
    with pytest.raises(ValueError, match="period_s"):
        TickSchedule(0.0, 0.0, LATE_MS)


def test_sleep_until_warms_then_spins_to_the_deadline() -> None:
    warmed: list[float] = []
    t0 = time.monotonic()
    deadline = t0 + 0.03
    asyncio.run(sleep_until(deadline, deadline - time.monotonic(), clock=time.monotonic,
                            lead_s=0.005, warm=warmed.append))
    assert warmed == [deadline]
    assert time.monotonic() >= deadline


def test_sleep_until_gives_up_spinning_on_a_frozen_clock() -> None:
    """An injected clock that never moves cannot hang the loop: the spin ends after twice the
    lead on the monotonic clock."""
    frozen = FakeClock(5.0)
    t0 = time.monotonic()
    asyncio.run(sleep_until(6.0, 0.001, clock=frozen, lead_s=0.01, warm=lambda _d: None))
    assert 0.02 <= time.monotonic() - t0 < 1.0


def test_sleep_until_without_a_lead_only_sleeps() -> None:
    warmed: list[float] = []
    asyncio.run(sleep_until(0.0, 0.001, clock=time.monotonic, lead_s=0.0, warm=warmed.append))
    assert warmed == []

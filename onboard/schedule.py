"""The control tick's timing: absolute deadlines on a fixed grid, with two rules for lateness.

The grid is ``start_s + k * period_s`` on the injected monotonic clock (F17: a wall-clock jump
changes nothing). Each deadline is one :class:`Slot`, which :meth:`TickSchedule.next` hands out
given the clock now:

- **on time** (``wait_s > 0``): sleep to the deadline (``sleep_until``), then tick;
- **missed** (the deadline is already past): counted (``deadline_misses``, ``miss_streak``) and
  - **skip-ahead**: missed by more than a period (a stall, a pause of the host) -> the grid is
    re-anchored at now instead of running every missed deadline back to back;
  - **no burst**: if the previous tick ran less than half a period ago (it was itself late),
    ticking now would put two setpoints in a burst, so this deadline is skipped
    (``slot.run`` is False) and the loop waits for the next one on the grid.

After each tick :meth:`TickSchedule.ticked` records how late it woke against its deadline
(``late_ms``; over ``late_tick_ms`` counts as a late tick and extends ``late_streak``) and
returns the interval since the previous tick. ``checks.flight_check`` turns ``miss_streak`` and
``late_streak`` into Hold (``limits.max_deadline_misses``, ``limits.max_late_ticks``, F11).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass

from onboard.counters import Counters, bounded_append


@dataclass(frozen=True)
class Slot:
    deadline_s: float  # the grid point this tick is for: lateness is measured against it
    wait_s: float  # > 0: time left to the deadline; <= 0: the deadline was missed by -wait_s
    run: bool  # False: missed and skipped (the no-burst rule)


class TickSchedule:
    def __init__(self, period_s: float, start_s: float, late_tick_ms: float,
                 counters: Counters | None = None) -> None:
        if not period_s > 0.0:
            raise ValueError(f"period_s: must be > 0, got {period_s}")
        self.period_s = period_s
        self.late_tick_ms = late_tick_ms
        self.counters = counters if counters is not None else Counters()
        self._next_s = start_s
        self._last_tick_s: float | None = None

    def next(self, now_s: float) -> Slot:
        """The next deadline on the grid, seen at ``now_s``."""
        c = self.counters
        self._next_s += self.period_s
        deadline_s = self._next_s
        wait_s = deadline_s - now_s
        if wait_s > 0.0:
            return Slot(deadline_s, wait_s, True)
        c.deadline_misses += 1
        c.miss_streak += 1
        if -wait_s > self.period_s:
            self._next_s = now_s  # skip the missed ticks instead of bursting them
        burst = (self._last_tick_s is not None
                 and now_s - self._last_tick_s < 0.5 * self.period_s)
        return Slot(deadline_s, wait_s, not burst)

    def ticked(self, slot: Slot, now_s: float) -> float | None:
        """Record the tick for ``slot`` run at ``now_s``: its lateness, the streaks. Returns
        the time since the previous tick (None for the first)."""
        c = self.counters
        if slot.wait_s > 0.0:
            c.miss_streak = 0
        late_s = now_s - slot.deadline_s
        bounded_append(c.late_ms, late_s * 1e3)
        if late_s * 1e3 > self.late_tick_ms:
            c.late_ticks += 1
            c.late_streak += 1
        else:
            c.late_streak = 0
        interval_s = None if self._last_tick_s is None else now_s - self._last_tick_s
        self._last_tick_s = now_s
        return interval_s


async def sleep_until(deadline_s: float, wait_s: float, *, clock: Callable[[], float],
                      lead_s: float, warm: Callable[[float], None]) -> None:
    """Sleep to ``lead_s`` before the deadline, ``warm(deadline_s)`` (the pipeline's shadow
    tick on copies: nothing changes), then spin to the deadline. The spin is bounded by twice
    the lead on the monotonic clock, so a frozen injected clock cannot hang the loop, and the
    loop never spins longer than that per tick (under SCHED_FIFO it must not hog a core)."""
    if lead_s <= 0.0:
        await asyncio.sleep(wait_s)
        return
    if wait_s > lead_s:
        await asyncio.sleep(wait_s - lead_s)
    warm(deadline_s)
    give_up = time.monotonic() + 2.0 * lead_s
    while clock() < deadline_s and time.monotonic() < give_up:
        pass

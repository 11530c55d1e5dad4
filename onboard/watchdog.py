"""Control-loop watchdog in its own thread (F3).

MAVSDK re-sends the last setpoint at 20 Hz by itself, so a control loop that hangs (a blocked
event loop, a task stuck in a C call, an exception swallowed somewhere) keeps a stale, possibly
non-zero command flowing and PX4's offboard-loss failsafe never fires. This watchdog runs in a
plain thread, so it keeps working when the event loop does not, and watches a timestamp the
control loop refreshes every tick (``kick``). Stale for longer than ``limit_s`` (2 control
periods by default) -> ``on_trip`` once: the daemon passes ``Vehicle.emergency_zero_and_hold``,
which sends a zero velocity setpoint through MAVSDK's sync plugin and then requests Hold.

The thread polls every 10 ms (or ``limit_s / 4`` if shorter), so it trips within
``limit_s + 10 ms``. The loop kicks at the *start* of each tick, so a send that hangs is caught
as well as a loop that never wakes. Time comes from the
injected monotonic clock (F17: a wall-clock jump changes nothing).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

log = logging.getLogger(__name__)


class Watchdog:
    def __init__(
        self,
        limit_s: float,
        on_trip: Callable[[], None],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not limit_s > 0.0:
            raise ValueError(f"limit_s: must be > 0, got {limit_s}")
        self.limit_s = limit_s
        self._on_trip = on_trip
        self._clock = clock
        self._last_kick = clock()
        self._armed = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.tripped = False
        self.tripped_at_s: float | None = None
        self.stale_s = 0.0

    def kick(self) -> None:
        """Called by the control loop every tick (a float store: safe across threads)."""
        self._last_kick = self._clock()

    def arm(self) -> None:
        """Start watching (from the first offboard setpoint on)."""
        self._last_kick = self._clock()
        self._armed = True

    def disarm(self) -> None:
        self._armed = False

    def start(self) -> Watchdog:
        self._thread = threading.Thread(target=self._run, name="kfrl-watchdog", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def _run(self) -> None:
        period = min(self.limit_s / 4.0, 0.01)
        while not self._stop.wait(period):
            if not self._armed or self.tripped:
                continue
            stale = self._clock() - self._last_kick
            if stale > self.limit_s:
                self.tripped = True
                self.tripped_at_s = self._clock()
                self.stale_s = stale
                log.error("watchdog: control loop stale for %.3f s (> %.3f s): zero velocity, "
                          "then Hold", stale, self.limit_s)
                try:
                    self._on_trip()
                except Exception:
                    log.exception("watchdog: trip action failed")

"""SCHED_FIFO for the event loop's thread, for the length of a ``with`` block.

``limits.realtime_priority`` > 0 asks for the real-time class on the thread that enters
:class:`RealtimePriority` (the daemon's event loop: tick, telemetry, camera). Threads started
from it inherit the class (MAVSDK's, the watchdog's); the detection worker calls
:meth:`RealtimePriority.normal_priority` as its initializer and goes back to SCHED_OTHER, so a
flood of frames cannot take a core away from everything else.

Refused (no root, no CAP_SYS_NICE, no rtprio limit, not Linux) -> one warning and normal
priority: the flight is no less safe for it, its ticks are only easier to delay (F11's late-tick
Hold still applies). On leaving, the thread gets back the scheduling it had, so ``daemon.run``
may be called in-process (the tests do). ``gcpause.FlightGc`` is the precedent: one object that
changes a process-wide setting and puts it back.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
from types import TracebackType
from typing import Any

log = logging.getLogger("onboard.daemon")  # a part of the daemon: its log lines read as before


def set_fifo(prio: int) -> tuple[tuple[int, Any] | None, str]:
    """SCHED_FIFO at ``prio`` for the calling thread: (the policy and parameters it had, "")
    or (None, why not)."""
    if not hasattr(os, "sched_setscheduler"):
        return None, "this platform has no sched_setscheduler"
    try:
        before = (os.sched_getscheduler(0), os.sched_getparam(0))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except OSError as e:  # PermissionError (EPERM) without the privilege
        return None, f"{e.strerror or e} (needs root, CAP_SYS_NICE or an rtprio limit)"
    return before, ""


def realtime_refusal(prio: int) -> str:
    """Why ``limits.realtime_priority = prio`` would not be applied here ("" if it would).
    Tried on a thread of its own, which ends with the try: the caller's scheduling is never
    touched."""
    box: list[str] = []
    t = threading.Thread(target=lambda: box.append(set_fifo(prio)[1]), name="kfrl-rt-probe")
    t.start()
    t.join()
    return box[0]


class RealtimePriority:
    """``with RealtimePriority(prio):`` the calling thread under SCHED_FIFO at ``prio`` (0: no
    change at all). ``applied`` is the priority in force (0: normal scheduling), ``reason`` why
    a requested one was refused ("" otherwise)."""

    def __init__(self, requested: int) -> None:
        self.requested = requested
        self.applied = 0
        self.reason = ""
        self._before: tuple[int, Any] | None = None

    def __enter__(self) -> RealtimePriority:
        if self.requested == 0:
            return self
        before, self.reason = set_fifo(self.requested)
        if before is not None:
            self._before = before
            self.applied = self.requested
            log.info("control loop thread at SCHED_FIFO priority %d", self.requested)
        if self.reason:
            log.warning("limits.realtime_priority = %d not applied: %s; the control loop runs "
                        "at normal priority", self.requested, self.reason)
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._before is None:
            return
        policy, param = self._before
        self._before = None
        try:
            os.sched_setscheduler(0, policy, param)
        except OSError as e:
            log.warning("could not restore the thread's scheduling policy: %s", e)

    def normal_priority(self) -> None:
        """A worker thread's initializer: leave the real-time class the loop thread passed on
        (nothing to do when it was never entered)."""
        if self._before is None:
            return
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))

"""The mock's one clock: every behaviour (failsafes, stream due times, stamps in the ground
truth, ``time_boot_ms``) reads it, so a test can drive the mock's time by hand.

A clock is any zero-argument callable returning seconds on a monotonic timeline; the default
is ``time.monotonic``, the host clock the daemon and the camera stamps share. The kernel's
receive stamps (``sitl.link``) are the one exception: they are CLOCK_REALTIME moved onto
CLOCK_MONOTONIC by the kernel's own offset, so they only mean something with the default clock.
"""

from __future__ import annotations

from typing import Protocol


class Clock(Protocol):
    def __call__(self) -> float: ...


class FakeClock:
    """A clock that moves only when told to (tests)."""

    def __init__(self, t_s: float = 1000.0) -> None:
        self.t_s = float(t_s)

    def __call__(self) -> float:
        return self.t_s

    def advance(self, dt_s: float) -> float:
        self.t_s += float(dt_s)
        return self.t_s

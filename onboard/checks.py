"""How a flight ends: the ``Outcome`` of the checks run on every tick while we command.

``flight_check`` is a pure function of the tick's ``Vitals`` and the pipeline's output; the
first check that fires decides (the order is the priority):

1. the watchdog tripped (F3; it already sent zero velocity and Hold from its own thread);
2. the mode left OFFBOARD after we saw it there: the operator took over (F15), we stop
   commanding and leave the mode alone; or OFFBOARD never showed within 3 s of the acked
   ``start()`` (PX4 sends HEARTBEAT as a constant 1 Hz stream, so a change shows within 1 s);
3. no telemetry for ``failsafe.link_lost_s`` (F1), no heartbeat for as long, or MAVSDK lost
   the heartbeat (F2);
4. ``limits.max_deadline_misses`` missed deadlines in a row, or ``limits.max_late_ticks`` late
   ticks in a row (F11);
5. the pipeline: the last gate is done, or its safety layer asked for Hold (F5, F10, F16).

``Outcome`` is a string enum: its values are the flight log's ``finish`` outcome, the summary's
``exit_reason`` and the ``failsafe: ...`` progress line, exactly as they were as strings.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from onboard.vehicle import OFFBOARD

OFFBOARD_CONFIRM_S = 3.0


class Outcome(enum.StrEnum):
    DONE = "done"
    SIGNAL = "signal"  # SIGINT/SIGTERM during the flight
    TAKEOVER = "takeover"
    WATCHDOG = "watchdog"
    CONTROL_ERROR = "control_error"  # the control tick raised mid-flight (F3: "or raises")
    LINK_LOST = "link_lost"
    HEARTBEAT_LOST = "heartbeat_lost"
    OFFBOARD_NOT_CONFIRMED = "hold:offboard_not_confirmed"
    DEADLINE_MISSES = "hold:deadline_misses"
    LATE_TICKS = "hold:late_ticks"
    FLIGHT_TIMEOUT = "hold:flight_timeout"
    # The safety layer's Hold reasons (``Safety.decide``), prefixed.
    STATE_NONFINITE = "hold:state_nonfinite"
    GEOFENCE_BREACH = "hold:geofence_breach"
    DETECTION_LOST = "hold:detection_lost"
    POLICY_NONFINITE = "hold:policy_nonfinite"
    SAFETY_OTHER = "hold:safety"  # a Hold reason not listed above (none today)

    @classmethod
    def safety_hold(cls, reason: str) -> Outcome:
        try:
            return cls(f"hold:{reason}")
        except ValueError:
            return cls.SAFETY_OTHER


@dataclass(frozen=True)
class Vitals:
    """What the checks read, as of one tick (times on the daemon's monotonic clock)."""

    now_s: float
    flight_t0_s: float | None  # offboard start
    mode: str | None
    seen_offboard: bool  # the mode was OFFBOARD at some point of this flight (this one included)
    watchdog_tripped: bool
    last_telemetry_s: float
    connected: bool
    miss_streak: int
    late_streak: int
    last_heartbeat_s: float | None = None  # None: not known (the heartbeat age is not checked)


@dataclass(frozen=True)
class Limits:
    link_lost_s: float
    max_deadline_misses: int
    max_late_ticks: int


def flight_check(v: Vitals, lim: Limits, done: bool, hold: bool,
                 hold_reason: str) -> Outcome | None:
    """None: fly on. ``done``/``hold``/``hold_reason``: the pipeline's ``TickOutput``."""
    if v.watchdog_tripped:
        return Outcome.WATCHDOG
    if v.mode != OFFBOARD:
        if v.seen_offboard:
            return Outcome.TAKEOVER
        if v.flight_t0_s is not None and v.now_s - v.flight_t0_s > OFFBOARD_CONFIRM_S:
            return Outcome.OFFBOARD_NOT_CONFIRMED  # start() was acked, the mode never showed
    if v.now_s - v.last_telemetry_s > lim.link_lost_s:
        return Outcome.LINK_LOST
    if v.last_heartbeat_s is not None and v.now_s - v.last_heartbeat_s > lim.link_lost_s:
        return Outcome.HEARTBEAT_LOST
    if not v.connected:
        return Outcome.HEARTBEAT_LOST
    if v.miss_streak >= lim.max_deadline_misses:
        return Outcome.DEADLINE_MISSES
    if v.late_streak >= lim.max_late_ticks:
        return Outcome.LATE_TICKS
    if done:
        return Outcome.DONE
    if hold:
        return Outcome.safety_hold(hold_reason)
    return None

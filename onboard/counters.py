"""What a flight counts, and ``summary.json`` (written beside ``flight.jsonl`` by ``flightlog``).

``Counters`` is plain data that the daemon's parts increment: the intake (datagrams, frames,
detections), the tick schedule (deadline misses, late ticks) and the tick (setpoints, coasting,
latencies). The latency lists are bounded (``bounded_append``): 200 000 samples is ~2.8 h at
20 Hz, after which a long flight's percentiles come from its first hours.

``summary`` is a pure function of them and of the flight's outcome; its keys are what the
benchmarks and the demo read, so they stay as they are.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from onboard.flightlog import FlightLog, percentiles
from onboard.watchdog import Watchdog

LATENCY_LIMIT = 200_000


@dataclass
class Counters:
    frames: int = 0
    bad_datagrams: int = 0
    datagrams_received: int = 0
    datagrams_superseded: int = 0  # replaced by a newer one before it was parsed
    # Still waiting, or mid-parse, when the camera stopped (the flight ended): with it,
    # datagrams_received == frames + bad_datagrams + datagrams_superseded + this, always.
    datagrams_unparsed: int = 0
    bad_by_reason: dict[str, int] = field(default_factory=dict)  # WireError.reason: a fixed set
    detections: int = 0
    detections_nonfinite: int = 0  # a good datagram whose gate maps to a non-finite world point
    ticks: int = 0
    deadline_misses: int = 0
    miss_streak: int = 0
    late_ticks: int = 0  # woke more than limits.late_tick_ms after the deadline (F11)
    late_streak: int = 0
    coasting_ticks: int = 0
    setpoints: int = 0
    detect_us: list[float] = field(default_factory=list)
    tick_us: list[float] = field(default_factory=list)
    send_us: list[float] = field(default_factory=list)
    interval_ms: list[float] = field(default_factory=list)
    late_ms: list[float] = field(default_factory=list)  # wake-up after the deadline


def bounded_append(lst: list[float], v: float, limit: int = LATENCY_LIMIT) -> None:
    if len(lst) < limit:
        lst.append(v)


def summary(code: int, c: Counters, *, exit_reason: str,
            gates_passed: Sequence[tuple[int, float]], n_gates: int | None,
            realtime_priority: int, nonfinite_actions: int, watchdog: Watchdog | None,
            gc: dict[str, Any], flightlog: FlightLog | None,
            px4_boot: tuple[float | None, int] = (None, 0)) -> dict[str, Any]:
    """``summary.json``: ``n_gates`` is None when the course never loaded; ``px4_boot`` is
    ``TelemetryCache.px4_boot()`` (the offset is None without ODOMETRY)."""
    tick_lat = {k: percentiles(v) for k, v in
                (("tick_us", c.tick_us), ("detect_us", c.detect_us), ("send_us", c.send_us),
                 ("interval_ms", c.interval_ms), ("late_ms", c.late_ms))}
    return {
        "exit_code": code,
        "exit_reason": exit_reason,
        "gates_passed": [{"gate": k, "t_s": t} for k, t in gates_passed],
        "n_gates": n_gates,
        "ticks": c.ticks, "setpoints": c.setpoints, "frames": c.frames,
        "detections": c.detections, "bad_datagrams": c.bad_datagrams,
        "datagrams_received": c.datagrams_received,
        "datagrams_superseded": c.datagrams_superseded,
        "datagrams_unparsed": c.datagrams_unparsed,
        "detections_nonfinite": c.detections_nonfinite,
        "bad_by_reason": dict(c.bad_by_reason),
        "deadline_misses": c.deadline_misses, "coasting_ticks": c.coasting_ticks,
        "late_ticks": c.late_ticks,
        "realtime_priority": realtime_priority,
        "nonfinite_actions": nonfinite_actions,
        "watchdog_tripped": bool(watchdog and watchdog.tripped),
        # When it tripped (the flight clock) and how stale the loop was then: a trip before
        # anything else went wrong points at a stall or a pause of the host.
        "watchdog_tripped_at_s": watchdog.tripped_at_s if watchdog else None,
        "watchdog_stale_s": round(watchdog.stale_s, 4) if watchdog else 0.0,
        "gc": gc,
        "latency": tick_lat,
        "log_failed": bool(flightlog and flightlog.failed),
        "log_flushes": flightlog.flushes if flightlog else 0,
        "log_flush_max_ms": round(flightlog.flush_max_ms, 3) if flightlog else 0.0,
        # Daemon clock minus PX4's boot time: PX4 time = t - offset (flight.ulg says the same).
        "px4_boot_offset_s": px4_boot[0], "px4_boot_offset_samples": px4_boot[1],
    }

"""``summary.json``: its keys (the demo, the benchmarks and operators read them) and values."""

from __future__ import annotations

from onboard.counters import LATENCY_LIMIT, Counters, bounded_append, summary
from onboard.watchdog import Watchdog

KEYS = ["exit_code", "exit_reason", "gates_passed", "n_gates", "ticks", "setpoints", "frames",
        "detections", "bad_datagrams", "datagrams_received", "datagrams_superseded",
        "datagrams_unparsed", "detections_nonfinite", "bad_by_reason", "deadline_misses",
        "coasting_ticks", "late_ticks", "realtime_priority", "nonfinite_actions",
        "watchdog_tripped", "watchdog_tripped_at_s", "watchdog_stale_s", "gc", "latency",
        "log_failed", "log_flushes", "log_flush_max_ms",
        # issue 15: the offset to PX4's boot time, appended after the keys that were there
        "px4_boot_offset_s", "px4_boot_offset_samples"]


def _summary(c: Counters, **kw) -> dict:
    args = dict(exit_reason="", gates_passed=[], n_gates=None, realtime_priority=0,
                nonfinite_actions=0, watchdog=None, gc={}, flightlog=None)
    args.update(kw)
    return summary(2, c, **args)


def test_keys_and_order_are_as_before() -> None:
    assert list(_summary(Counters())) == KEYS
    assert list(_summary(Counters())["latency"]) == ["tick_us", "detect_us", "send_us",
                                                      "interval_ms", "late_ms"]


def test_a_flight_that_never_loaded() -> None:
    s = _summary(Counters(), exit_reason="course: missing")
    assert s["exit_code"] == 2 and s["n_gates"] is None and s["exit_reason"] == "course: missing"
    assert (s["watchdog_tripped"], s["watchdog_tripped_at_s"], s["watchdog_stale_s"]) == (
        False, None, 0.0)
    assert (s["log_failed"], s["log_flushes"], s["log_flush_max_ms"]) == (False, 0, 0.0)
    assert (s["px4_boot_offset_s"], s["px4_boot_offset_samples"]) == (None, 0)


def test_the_offset_to_px4s_boot_time_is_reported() -> None:
    s = _summary(Counters(), px4_boot=(1234.5, 300))
    assert (s["px4_boot_offset_s"], s["px4_boot_offset_samples"]) == (1234.5, 300)


def test_counts_and_the_watchdog_are_reported() -> None:
    c = Counters(ticks=7, setpoints=5, deadline_misses=1, late_ticks=2,
                 bad_by_reason={"magic": 3})
    w = Watchdog(0.1, lambda: None)
    w.tripped, w.tripped_at_s, w.stale_s = True, 12.5, 0.123456
    s = _summary(c, gates_passed=[(0, 3.9)], n_gates=2, watchdog=w, realtime_priority=20)
    assert (s["ticks"], s["setpoints"], s["deadline_misses"], s["late_ticks"]) == (7, 5, 1, 2)
    assert s["gates_passed"] == [{"gate": 0, "t_s": 3.9}] and s["n_gates"] == 2
    assert s["bad_by_reason"] == {"magic": 3} and s["bad_by_reason"] is not c.bad_by_reason
    assert (s["watchdog_tripped"], s["watchdog_tripped_at_s"], s["watchdog_stale_s"]) == (
        True, 12.5, 0.1235)
    assert s["realtime_priority"] == 20


def test_latency_lists_are_bounded() -> None:
    lst: list[float] = []
    for _ in range(3):
        bounded_append(lst, 1.0, limit=2)
    assert lst == [1.0, 1.0] and LATENCY_LIMIT == 200_000

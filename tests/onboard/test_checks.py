"""The per-tick flight checks: a pure function, its order, and outcomes spelled as before."""

from __future__ import annotations

import ast
import json
import math
from dataclasses import replace
from pathlib import Path

import pytest

from onboard.checks import OFFBOARD_CONFIRM_S, Limits, Outcome, Vitals, flight_check

LIM = Limits(link_lost_s=3.0, max_deadline_misses=5, max_late_ticks=10)
OK = Vitals(now_s=10.0, flight_t0_s=5.0, mode="OFFBOARD", seen_offboard=True,
            watchdog_tripped=False, last_telemetry_s=9.97, connected=True, miss_streak=0,
            late_streak=0)


def _check(v: Vitals = OK, done: bool = False, hold: bool = False,
           reason: str = "ok") -> Outcome | None:
    return flight_check(v, LIM, done, hold, reason)


def test_a_healthy_tick_flies_on() -> None:
    assert _check() is None


@pytest.mark.parametrize(("change", "outcome"), [
    ({"watchdog_tripped": True}, Outcome.WATCHDOG),
    ({"mode": "POSCTL"}, Outcome.TAKEOVER),
    ({"mode": "HOLD", "seen_offboard": False, "now_s": 5.0 + OFFBOARD_CONFIRM_S + 0.01},
     Outcome.OFFBOARD_NOT_CONFIRMED),
    ({"last_telemetry_s": 10.0 - 3.01}, Outcome.LINK_LOST),
    ({"connected": False}, Outcome.HEARTBEAT_LOST),
    ({"miss_streak": 5}, Outcome.DEADLINE_MISSES),
    ({"late_streak": 10}, Outcome.LATE_TICKS),
])
def test_each_check_fires(change: dict, outcome: Outcome) -> None:
    assert _check(replace(OK, **change)) is outcome


def test_offboard_not_yet_shown_is_given_time() -> None:
    v = replace(OK, mode="HOLD", seen_offboard=False, now_s=5.0 + OFFBOARD_CONFIRM_S - 0.01)
    assert _check(v) is None


def test_the_pipeline_decides_last() -> None:
    assert _check(done=True) is Outcome.DONE
    assert _check(hold=True, reason="geofence_breach") is Outcome.GEOFENCE_BREACH
    # The vehicle's state outranks the pipeline's: a lost link is reported as such.
    lost = replace(OK, last_telemetry_s=-math.inf)
    assert _check(lost, done=True, hold=True, reason="detection_lost") is Outcome.LINK_LOST


def test_the_order_is_the_priority() -> None:
    everything = replace(OK, watchdog_tripped=True, mode="POSCTL", last_telemetry_s=0.0,
                         connected=False, miss_streak=99, late_streak=99)
    order = [({}, Outcome.WATCHDOG), ({"watchdog_tripped": False}, Outcome.TAKEOVER),
             ({"mode": "OFFBOARD"}, Outcome.LINK_LOST), ({"last_telemetry_s": 10.0},
                                                         Outcome.HEARTBEAT_LOST),
             ({"connected": True}, Outcome.DEADLINE_MISSES), ({"miss_streak": 0},
                                                              Outcome.LATE_TICKS),
             ({"late_streak": 0}, Outcome.DONE)]
    v = everything
    for change, outcome in order:
        v = replace(v, **change)
        assert _check(v, done=True, hold=True, reason="policy_nonfinite") is outcome


def test_outcomes_read_as_the_strings_they_were() -> None:
    """Logs, summary.json and the progress line carry the value, as before the enum."""
    assert f"failsafe: {Outcome.LATE_TICKS}" == "failsafe: hold:late_ticks"
    assert "%s" % Outcome.DONE == "done"  # noqa: UP031 (what logging does)
    assert json.dumps({"outcome": Outcome.TAKEOVER}) == '{"outcome": "takeover"}'
    assert Outcome.WATCHDOG == "watchdog" and Outcome.FLIGHT_TIMEOUT == "hold:flight_timeout"


SAFETY = Path(__file__).resolve().parents[2] / "onboard" / "safety.py"


def test_every_safety_hold_reason_has_its_outcome() -> None:
    """Each ``Decision(..., hold=True, "reason", ...)`` in safety.py maps to its own member."""
    reasons = set()
    for node in ast.walk(ast.parse(SAFETY.read_text())):
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
                and node.func.id == "Decision" and len(node.args) >= 3
                and isinstance(node.args[2], ast.Constant)
                and not (isinstance(node.args[1], ast.Constant) and node.args[1].value is False)):
            reasons.add(node.args[2].value)
    assert reasons >= {"state_nonfinite", "geofence_breach", "detection_lost", "policy_nonfinite"}
    for r in reasons:
        assert Outcome.safety_hold(r).value == f"hold:{r}", r
    assert Outcome.safety_hold("something_new") is Outcome.SAFETY_OTHER

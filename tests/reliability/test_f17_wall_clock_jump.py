"""F17: the wall clock jumps an hour forward, then two back, mid-flight: every deadline
(control tick, watchdog, link-loss, detection age) is on the monotonic clock, so nothing fires
early or late."""

from __future__ import annotations

import ast
import math
import time
from pathlib import Path

import numpy as np
import pytest

from onboard import daemon
from onboard.contract import DT_S
from onboard.watchdog import Watchdog

from ._flight import assert_setpoints_safe, fly, wait_offboard

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]

ONBOARD = Path(__file__).resolve().parents[2] / "onboard"


def test_F17_wall_clock_jump(tmp_path: Path, model_paths, monkeypatch) -> None:
    real_time = time.time
    offset = {"s": 0.0}
    monkeypatch.setattr(time, "time", lambda: real_time() + offset["s"])

    def jump(_mock, ctl, marks) -> None:
        wait_offboard(ctl)
        time.sleep(0.5)
        marks["fwd"] = ctl.status()["time_s"]
        offset["s"] = 3600.0
        time.sleep(1.0)
        marks["back"] = ctl.status()["time_s"]
        offset["s"] = -3600.0

    f = fly(tmp_path, model_paths["pursuit"], seed=4, fault=jump)
    assert f.code == daemon.EXIT_OK and f.daemon.exit_reason == "done"
    assert not f.daemon.watchdog.tripped
    # A few misses are the host's (a 175 ms pause of this VM misses 4 deadlines); a loop timed
    # on the wall clock would find every deadline of the hour past, or none for an hour.
    assert f.daemon.counters.deadline_misses <= 10
    ticks = [r["t"] for r in f.records() if r.get("kind") == "tick" and r["phase"] == "fly"]
    iv = np.diff(ticks)
    # No long sleep, and no burst. A sleep computed on the wall clock would last the jump
    # (3600 s) or the rest of the flight; the bound is far below that and above the host pauses
    # this VM shows (107-175 ms, see TEST_WATCHDOG_PERIODS). Deadlines stay on the monotonic
    # grid, so a tick that a stall made late is followed by a short interval to the next
    # deadline (seen: 88 + 12 ms on an otherwise idle machine); a burst would put two short
    # intervals in a row, which the loop never does (test_f11's burst test).
    assert iv.max() < 0.5
    assert (iv[:-1] + iv[1:]).min() > 1.5 * DT_S
    assert len(iv) <= round((ticks[-1] - ticks[0]) / DT_S) + 1
    assert ticks[0] < f.marks["fwd"] and ticks[-1] > f.marks["back"]
    assert_setpoints_safe(f.setpoints)


def _watch_once(monkeypatch) -> tuple[list[float], float, float]:
    """Kick every 10 ms for 0.3 s while the wall clock flips +-2 h, then stop kicking. Returns
    the trip times during the kicks, the trip's delay after the last kick, and the longest
    gap this thread saw between two of its own clock reads (a pause of the host)."""
    tripped: list[float] = []
    w = Watchdog(0.05, lambda: tripped.append(time.monotonic())).start()
    w.arm()
    real_time = time.time
    t_prev = time.monotonic()
    gap_max_s = 0.0
    try:
        for k in range(30):
            w.kick()
            for half in range(2):
                time.sleep(0.005)
                now = time.monotonic()
                gap_max_s, t_prev = max(gap_max_s, now - t_prev), now
                if half == 0:  # the wall clock jumps half-way between two kicks
                    monkeypatch.setattr(time, "time",
                                        lambda k=k: real_time() + (-1) ** k * 7200.0)
        while_kicked = list(tripped)
        t_last = time.monotonic()
        w.kick()
        deadline = time.monotonic() + 1.0
        t_prev = t_last
        while not tripped[len(while_kicked):] and time.monotonic() < deadline:
            time.sleep(0.005)
            now = time.monotonic()
            gap_max_s, t_prev = max(gap_max_s, now - t_prev), now
    finally:
        w.stop()
    after = tripped[len(while_kicked):]
    return while_kicked, (after[0] - t_last) if after else math.inf, gap_max_s


def test_F17_watchdog_ignores_wall_clock(monkeypatch) -> None:
    """A watchdog kicked every 10 ms never trips however the wall clock moves, and trips on
    its (monotonic) clock once the kicks stop. A run in which the host paused this process
    (a gap of 30 ms or more between two 5 ms sleeps; this VM pauses for up to 175 ms now
    and then) proves nothing either way and is repeated, up to three runs."""
    for _ in range(3):
        while_kicked, trip_delay_s, gap_max_s = _watch_once(monkeypatch)
        if gap_max_s < 0.03:
            break
    assert gap_max_s < 0.03, f"the host paused in all three runs ({gap_max_s * 1e3:.0f} ms)"
    assert not while_kicked
    assert 0.05 <= trip_delay_s <= 0.05 + 0.04


#: Where onboard/ may read the wall clock: recorded, never compared with anything.
WALL_CLOCK_RECORDED = {("flightlog.py", "__init__"): "the log header's UTC tie-in (clock.unix_s)"}


def _wall_clock_reads(tree: ast.AST) -> list[tuple[str, int, str]]:
    """(enclosing function, line, "time.time") for every wall-clock read in a module."""
    found = []

    def visit(node: ast.AST, func: str) -> None:
        for child in ast.iter_child_nodes(node):
            name = child.name if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef) else func
            if (isinstance(child, ast.Attribute) and isinstance(child.value, ast.Name)
                    and child.value.id in ("time", "datetime")
                    and child.attr in ("time", "time_ns", "now", "utcnow")):
                found.append((func, child.lineno, f"{child.value.id}.{child.attr}"))
            visit(child, name)

    visit(tree, "<module>")
    return found


def test_F17_no_wall_clock_in_onboard_deadlines() -> None:
    """No deadline may use the wall clock: only the log directory's name (``time.strftime``)
    and the reads listed in ``WALL_CLOCK_RECORDED`` touch it."""
    offenders = []
    allowed_seen = set()
    for path in sorted(ONBOARD.glob("*.py")):
        for func, line, what in _wall_clock_reads(ast.parse(path.read_text())):
            if (path.name, func) in WALL_CLOCK_RECORDED:
                allowed_seen.add((path.name, func))
                continue
            offenders.append(f"{path.name}:{line} {what}")
    assert allowed_seen == set(WALL_CLOCK_RECORDED), "an allowed read moved: update the list"
    assert not offenders, offenders

"""F17: the wall clock jumps an hour forward, then two back, mid-flight: every deadline
(control tick, watchdog, link-loss, detection age) is on the monotonic clock, so nothing fires
early or late. Every wall-clock read Python offers is moved (``patch_wall_clock``); a source
scan of ``onboard/`` finds any wall-clock read in whatever form it is written (import aliases,
``from`` imports, datetime, ``clock_gettime`` with a non-monotonic clock), and is itself
tested on snippets of each form."""

from __future__ import annotations

import ast
import datetime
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


def patch_wall_clock(monkeypatch, offset: dict[str, float]) -> None:
    """Every wall-clock read Python offers this process, moved by ``offset["s"]``: time.time,
    time.time_ns, clock_gettime(_ns)(CLOCK_REALTIME) and datetime's now/utcnow/today (through
    the module attribute: a name imported before the patch keeps the real class, which the
    source scan below covers). Monotonic clocks are left alone."""
    real_time, real_time_ns = time.time, time.time_ns
    real_gettime, real_gettime_ns = time.clock_gettime, time.clock_gettime_ns

    def shift_s() -> float:
        return offset["s"]

    def clock_gettime(clk: int) -> float:
        return real_gettime(clk) + (shift_s() if clk == time.CLOCK_REALTIME else 0.0)

    def clock_gettime_ns(clk: int) -> int:
        extra = int(shift_s() * 1e9) if clk == time.CLOCK_REALTIME else 0
        return real_gettime_ns(clk) + extra

    class JumpingDatetime(datetime.datetime):
        @classmethod
        def now(cls, tz=None):  # type: ignore[override]
            return super().now(tz) + datetime.timedelta(seconds=shift_s())

        @classmethod
        def utcnow(cls):  # type: ignore[override]
            return super().utcnow() + datetime.timedelta(seconds=shift_s())

        @classmethod
        def today(cls):  # type: ignore[override]
            return super().today() + datetime.timedelta(seconds=shift_s())

    monkeypatch.setattr(time, "time", lambda: real_time() + shift_s())
    monkeypatch.setattr(time, "time_ns", lambda: real_time_ns() + int(shift_s() * 1e9))
    monkeypatch.setattr(time, "clock_gettime", clock_gettime)
    monkeypatch.setattr(time, "clock_gettime_ns", clock_gettime_ns)
    monkeypatch.setattr(datetime, "datetime", JumpingDatetime)


def test_patch_wall_clock_moves_every_wall_clock_read(monkeypatch) -> None:
    """Control for the flight below: each read it patches does jump, the monotonic one not."""
    offset = {"s": 0.0}
    patch_wall_clock(monkeypatch, offset)
    before = (time.time(), time.time_ns(), time.clock_gettime(time.CLOCK_REALTIME),
              datetime.datetime.now().timestamp(), time.monotonic())
    offset["s"] = 3600.0
    after = (time.time(), time.time_ns(), time.clock_gettime(time.CLOCK_REALTIME),
             datetime.datetime.now().timestamp(), time.monotonic())
    assert after[0] - before[0] == pytest.approx(3600.0, abs=1.0)
    assert (after[1] - before[1]) / 1e9 == pytest.approx(3600.0, abs=1.0)
    assert after[2] - before[2] == pytest.approx(3600.0, abs=1.0)
    assert after[3] - before[3] == pytest.approx(3600.0, abs=1.0)
    assert after[4] - before[4] < 1.0


def test_F17_wall_clock_jump(tmp_path: Path, model_paths, monkeypatch) -> None:
    offset = {"s": 0.0}
    patch_wall_clock(monkeypatch, offset)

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
WALL_CLOCK_RECORDED = {
    ("flightlog.py", "__init__"): "the log header's UTC tie-in (clock.unix_s)",
    ("daemon.py", "__init__"): "the default log directory's name (time.strftime)",
}

#: Functions that return the wall clock (a reference counts: ``clock=time.time`` is a read).
_WALL_FUNCS = {"time.time", "time.time_ns", "datetime.datetime.now", "datetime.datetime.utcnow",
               "datetime.datetime.today", "datetime.date.today"}
_WALL_CLOCK_IDS = {"time.CLOCK_REALTIME", "time.CLOCK_TAI"}
_MONOTONIC_CLOCK_IDS = {"time.CLOCK_MONOTONIC", "time.CLOCK_MONOTONIC_RAW", "time.CLOCK_BOOTTIME"}
_CLOCK_GETTIME = {"time.clock_gettime", "time.clock_gettime_ns"}
#: Formatting functions that read the wall clock when given no time: (name, args needed).
_NOW_BY_DEFAULT = {"time.strftime": 2, "time.localtime": 1, "time.gmtime": 1, "time.ctime": 1,
                   "time.asctime": 1}


def _aliases(tree: ast.AST) -> dict[str, str]:
    """Local name -> qualified name, from every import in the module (any scope)."""
    names: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.asname:
                    names[a.asname] = a.name
                else:
                    names[a.name.split(".")[0]] = a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for a in node.names:
                names[a.asname or a.name] = f"{node.module}.{a.name}"
    return names


def _qualified(node: ast.AST, names: dict[str, str]) -> str | None:
    if isinstance(node, ast.Name):
        return names.get(node.id)
    if isinstance(node, ast.Attribute):
        base = _qualified(node.value, names)
        return None if base is None else f"{base}.{node.attr}"
    return None


def _call_reads_wall_clock(node: ast.Call, names: dict[str, str]) -> str | None:
    what = _qualified(node.func, names)
    n_args = len(node.args) + len(node.keywords)
    if what in _CLOCK_GETTIME:
        clk = _qualified(node.args[0], names) if node.args else None
        return None if clk in _MONOTONIC_CLOCK_IDS else f"{what}({clk or 'a clock id'})"
    if what in _NOW_BY_DEFAULT and n_args < _NOW_BY_DEFAULT[what]:
        return f"{what}() of now"
    if (isinstance(node.func, ast.Name) and node.func.id == "getattr" and len(node.args) >= 2
            and isinstance(node.args[1], ast.Constant)):
        target = f"{_qualified(node.args[0], names)}.{node.args[1].value}"
        if target in _WALL_FUNCS:
            return f"getattr {target}"
    return None


def _wall_clock_reads(tree: ast.AST) -> list[tuple[str, int, str]]:
    """(enclosing function, line, what) for every wall-clock read in a module."""
    names = _aliases(tree)
    found: list[tuple[str, int, str]] = []

    def visit(node: ast.AST, func: str) -> None:
        for child in ast.iter_child_nodes(node):
            name = child.name if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef) else func
            if isinstance(child, ast.Name | ast.Attribute) and isinstance(child.ctx, ast.Load):
                what = _qualified(child, names)
                if what in _WALL_FUNCS or what in _WALL_CLOCK_IDS:
                    found.append((func, child.lineno, what))
            elif isinstance(child, ast.Call):
                what = _call_reads_wall_clock(child, names)
                if what is not None:
                    found.append((func, child.lineno, what))
            visit(child, name)

    visit(tree, "<module>")
    return found


@pytest.mark.parametrize("snippet", [
    "import time\nt = time.time()",
    "import time\nt = time.time_ns()",
    "import time as tm\nt = tm.time()",
    "from time import time\nt = time()",
    "from time import time as now\nt = now()",
    "from time import time_ns\nt = time_ns()",
    "import time\nclock = time.time",  # a reference is a read, later
    "import datetime\nt = datetime.datetime.now()",
    "import datetime\nt = datetime.datetime.utcnow()",
    "import datetime\nt = datetime.date.today()",
    "import datetime as dt\nt = dt.datetime.now()",
    "from datetime import datetime\nt = datetime.now()",
    "from datetime import datetime as D\nt = D.today()",
    "from datetime import date\nt = date.today()",
    "import time\nt = time.clock_gettime(time.CLOCK_REALTIME)",
    "import time\nt = time.clock_gettime_ns(time.CLOCK_REALTIME)",
    "import time\nt = time.clock_gettime(time.CLOCK_TAI)",
    "from time import CLOCK_REALTIME, clock_gettime\nt = clock_gettime(CLOCK_REALTIME)",
    "import time\nt = time.clock_gettime(0)",  # 0 is CLOCK_REALTIME on Linux
    "import time\nclk = 0\nt = time.clock_gettime(clk)",  # an unknown clock id
    "import functools, time\nf = functools.partial(time.clock_gettime, time.CLOCK_REALTIME)",
    "import time\nt = getattr(time, 'time')()",
    "import time\ns = time.strftime('%H:%M')",
    "import time\ns = time.localtime()",
    "def f():\n    import time\n    return time.time()",
])
def test_F17_scan_finds_each_form_of_wall_clock_read(snippet: str) -> None:
    assert _wall_clock_reads(ast.parse(snippet)), snippet


@pytest.mark.parametrize("snippet", [
    "import time\nt = time.monotonic()",
    "import time\nt = time.perf_counter_ns()",
    "import time\nt = time.clock_gettime(time.CLOCK_MONOTONIC)",
    "from time import monotonic as time\nt = time()",  # the name says time, the clock is not
    "import time\ns = time.strftime('%H:%M', time.gmtime(0.0))",
    "import datetime\nd = datetime.timedelta(seconds=1)",
    "def time():\n    return 0.0\nt = time()",  # a local function, not the module's
])
def test_F17_scan_passes_monotonic_and_formatting(snippet: str) -> None:
    assert not _wall_clock_reads(ast.parse(snippet)), snippet


def test_F17_no_wall_clock_in_onboard_deadlines() -> None:
    """No deadline may use the wall clock: only the reads listed in ``WALL_CLOCK_RECORDED``
    touch it, in every module of ``onboard/`` (sub-packages included)."""
    offenders = []
    allowed_seen = set()
    for path in sorted(ONBOARD.rglob("*.py")):
        rel = path.relative_to(ONBOARD).as_posix()
        for func, line, what in _wall_clock_reads(ast.parse(path.read_text())):
            if (rel, func) in WALL_CLOCK_RECORDED:
                allowed_seen.add((rel, func))
                continue
            offenders.append(f"{rel}:{line} {what}")
    assert allowed_seen == set(WALL_CLOCK_RECORDED), "an allowed read moved: update the list"
    assert not offenders, offenders

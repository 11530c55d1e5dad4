"""F1 (full link loss) and F2 (heartbeats lost, data still flowing), at the row's 3 s: detected
within 3 s of the cut (the product's ``failsafe.link_lost_s`` is 2 s: two missed 1 Hz
heartbeats, a tick on top, and room for a pause of the host), and never back into offboard
when the link or the heartbeats return while the daemon is still running. Each cut comes right
after a heartbeat (``right_after_a_heartbeat``), so the bound tests the timeout itself."""

from __future__ import annotations

import contextlib
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mavlink

from onboard import daemon
from onboard.config import FailsafeConfig, load_config

from ._flight import assert_setpoints_safe, fly, wait_offboard

pytestmark = [pytest.mark.integration, pytest.mark.filterwarnings("ignore::ResourceWarning")]

ROW_DETECTION_S = 3.0  # RELIABILITY.md F1/F2: "detected within 3 s"


@contextlib.contextmanager
def heartbeat_listener() -> Iterator[tuple[socket.socket, list[str]]]:
    """A socket the mock also streams to (``--gcs-port``), and the mock's extra arguments."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        yield sock, ["--gcs-port", str(sock.getsockname()[1])]


def right_after_a_heartbeat(sock: socket.socket, action: Callable[[], None]) -> float:
    """``action()`` as soon as the next HEARTBEAT arrives; returns when it arrived (the cut's
    time for the bound: never later than the cut itself). Cut then, the last heartbeat anyone
    heard is as young as it gets, so detection takes the whole timeout: a 3 s one (MAVSDK's,
    or the old default) lands past the row's 3 s instead of passing by the heartbeat's phase."""
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    sock.setblocking(False)
    with contextlib.suppress(BlockingIOError):
        while True:
            sock.recv(65536)  # what queued before now
    sock.settimeout(3.0)
    while True:
        for msg in parser.parse_buffer(sock.recv(65536)) or []:
            if msg.get_type() == "HEARTBEAT":
                t_s = time.monotonic()  # the mock's clock is this host's monotonic clock
                action()
                return t_s


def test_link_lost_default_leaves_margin() -> None:
    """Detection is ``link_lost_s`` after the last sample or heartbeat plus a tick: the product's
    value (the field's default and the bundled flight.toml, which the test flights load) must
    leave the row's 3 s room for a tick and a pause of the host, with margin."""
    for link_lost_s in (FailsafeConfig().link_lost_s, load_config(None).failsafe.link_lost_s):
        assert link_lost_s + 0.05 + 0.2 <= ROW_DETECTION_S - 0.5


def test_F01_full_link_loss(tmp_path: Path, model_paths, caplog) -> None:
    def cut_link(_mock, ctl, marks) -> None:
        wait_offboard(ctl)
        time.sleep(0.5)
        marks["cut"] = right_after_a_heartbeat(hb, lambda: ctl.drop_all(True))
        time.sleep(3.0)
        marks["back"] = ctl.status()["time_s"]
        ctl.drop_all(False)  # the link comes back: nobody may resume offboard
        time.sleep(2.0)

    with heartbeat_listener() as (hb, extra):
        f = fly(tmp_path, model_paths["pursuit"], seed=8, fault=cut_link, mock_extra=extra)
    assert f.code == daemon.EXIT_FAILSAFE
    assert f.daemon.exit_reason in ("link_lost", "heartbeat_lost")  # whichever timer first
    finish = f.events("finish")
    assert 0.0 < finish[0]["t"] - f.marks["cut"] <= ROW_DETECTION_S
    # The daemon was still running when the link came back (it ticked after that), so "never
    # resumes" is tested against a live daemon, not one that had already exited.
    ticks = [r["t"] for r in f.records() if r.get("kind") == "tick"]
    assert max(ticks) > f.marks["back"]
    assert not f.offboard_requests_after(f.marks["cut"])  # never resumed, also after "back"
    # Nothing at all from the policy after the link came back (MAVSDK's re-send stopped too).
    assert not [sp for sp in f.setpoints if sp["t_s"] > f.marks["back"] + 0.2]
    assert_setpoints_safe(f.setpoints)
    assert f.final_mode != "OFFBOARD"
    assert "flight ended by failsafe: " in caplog.text


def test_F02_heartbeat_lost_data_flowing(tmp_path: Path, model_paths, caplog) -> None:
    def drop_heartbeats(_mock, ctl, marks) -> None:
        wait_offboard(ctl)
        time.sleep(0.3)
        marks["cut"] = right_after_a_heartbeat(hb, lambda: ctl.drop_heartbeats(True))
        time.sleep(ROW_DETECTION_S + 0.5)
        marks["back"] = ctl.status()["time_s"]
        ctl.drop_heartbeats(False)  # heartbeats return: the daemon sees the mode again
        time.sleep(2.0)

    with heartbeat_listener() as (hb, extra):
        f = fly(tmp_path, model_paths["pursuit"], seed=9, fault=drop_heartbeats, mock_extra=extra)
    assert f.code == daemon.EXIT_FAILSAFE and f.daemon.exit_reason == "heartbeat_lost"
    finish = f.events("finish")
    assert 0.0 < finish[0]["t"] - f.marks["cut"] <= ROW_DETECTION_S
    # The daemon stopped offboard (it can still reach PX4): Hold by command after the cut,
    # within the row's bound too (the command and its ACK use the data that still flows).
    hold = [m for m in f.modes_after(f.marks["cut"]) if m["to"] == "HOLD"]
    assert hold and hold[0]["reason"] == "command"
    assert hold[0]["t_s"] - f.marks["cut"] <= ROW_DETECTION_S
    # Heartbeats back while the daemon still runs (it ticked after that): it never asks for
    # OFFBOARD again and sends no setpoint (MAVSDK's re-send ended with the Hold).
    ticks = [r["t"] for r in f.records() if r.get("kind") == "tick"]
    assert max(ticks) > f.marks["back"]
    assert not f.offboard_requests_after(f.marks["cut"])
    assert not [sp for sp in f.setpoints if sp["t_s"] > f.marks["back"]]
    assert f.final_mode == "HOLD"
    assert_setpoints_safe(f.setpoints)
    assert "flight ended by failsafe: heartbeat_lost" in caplog.text


def test_F02_heartbeat_age_is_checked_without_a_vehicle() -> None:
    """The rule behind F2, on a fake clock: the heartbeat's age is what the mode and armed
    samples (one per HEARTBEAT) say, positions do not refresh it, and past ``link_lost_s`` the
    check ends the flight even while telemetry is fresh and MAVSDK still says connected."""
    from onboard.checks import Limits, Outcome, Vitals, flight_check
    from onboard.telemetry import TelemetryCache
    from onboard.vehicle import PoseSample

    now = {"s": 100.0}
    tm = TelemetryCache(lambda: now["s"])
    tm.on_mode("OFFBOARD")
    tm.on_armed(True)
    now["s"] = 102.5
    tm.on_position(PoseSample((0.0, 0.0, -2.0), (0.0, 0.0, 0.0)))
    assert tm.last_heartbeat_s == 100.0 and tm.last_telemetry_s == 102.5
    lim = Limits(link_lost_s=2.0, max_deadline_misses=10, max_late_ticks=20)

    def vitals(t_s: float) -> Vitals:
        return Vitals(t_s, 90.0, "OFFBOARD", True, False, tm.last_telemetry_s, True, 0, 0,
                      tm.last_heartbeat_s)

    assert flight_check(vitals(101.9), lim, False, False, "") is None
    assert flight_check(vitals(102.1), lim, False, False, "") is Outcome.HEARTBEAT_LOST
    now["s"] = 102.6
    tm.on_armed(True)  # the next heartbeat
    assert flight_check(vitals(102.7), lim, False, False, "") is None

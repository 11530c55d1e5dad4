"""The telemetry cache: synchronous ``on_*`` handlers on a fake clock."""

from __future__ import annotations

import asyncio
import logging
import math

import numpy as np
import pytest

from onboard.telemetry import TelemetryCache
from onboard.vehicle import Attitude, PoseSample


class FakeClock:
    def __init__(self) -> None:
        self.t_s = 50.0

    def __call__(self) -> float:
        return self.t_s


def test_positions_are_stamped_on_arrival_with_the_latest_yaw() -> None:
    clock = FakeClock()
    tm = TelemetryCache(clock)
    assert tm.poses.latest() is None and tm.altitude_m() is None
    tm.on_attitude(Attitude(0.1, -0.2, 1.5))
    tm.on_position(PoseSample((1.0, 2.0, -3.0), (0.5, 0.0, 0.0)))
    t, pos, vel, yaw = tm.poses.latest()
    assert t == 50.0 and yaw == 1.5
    np.testing.assert_array_equal(pos, [1.0, 2.0, -3.0])
    np.testing.assert_array_equal(vel, [0.5, 0.0, 0.0])
    assert (tm.roll_rad, tm.pitch_rad) == (0.1, -0.2)
    assert tm.altitude_m() == 3.0
    assert tm.position_seen.is_set() and tm.last_telemetry_s == 50.0


def test_which_samples_count_as_fresh_telemetry() -> None:
    """Position, mode and armed move the link-loss clock; attitude, home and the connection
    state do not (the mock and PX4 stream those independently)."""
    clock = FakeClock()
    tm = TelemetryCache(clock)
    assert tm.last_telemetry_s == -math.inf
    for step, fresh in [(lambda: tm.on_attitude(Attitude(0.0, 0.0, 0.0)), False),
                        (tm.on_home, False), (lambda: tm.on_connection(True), False),
                        (lambda: tm.on_mode("HOLD"), True), (lambda: tm.on_armed(True), True),
                        (lambda: tm.on_position(PoseSample((0, 0, 0), (0, 0, 0))), True)]:
        before = tm.last_telemetry_s
        clock.t_s += 0.1
        tm.changed.clear()
        step()
        assert (tm.last_telemetry_s == clock.t_s) is fresh
        assert tm.changed.is_set() is fresh
        if not fresh:
            assert tm.last_telemetry_s == before
    assert tm.home_seen and tm.home.is_set() and tm.armed and tm.mode == "HOLD"


def test_on_mode_says_whether_it_changed() -> None:
    tm = TelemetryCache(FakeClock())
    assert tm.on_mode("HOLD") is True
    assert tm.on_mode("HOLD") is False
    assert tm.on_mode("OFFBOARD") is True and tm.mode == "OFFBOARD"


def test_a_lost_heartbeat_is_logged(caplog) -> None:
    tm = TelemetryCache(FakeClock())
    with caplog.at_level(logging.ERROR):
        tm.on_connection(False)
    assert not tm.connected and "disconnected (no heartbeat)" in caplog.text


def test_wait_change_waits_for_the_next_fresh_sample() -> None:
    async def scenario() -> None:
        tm = TelemetryCache(FakeClock())
        tm.on_armed(False)  # an old sample: already set, cleared by the wait
        waiter = asyncio.create_task(tm.wait_change())
        await asyncio.sleep(0)
        assert not waiter.done()
        tm.on_attitude(Attitude(0.0, 0.0, 0.0))
        await asyncio.sleep(0)
        assert not waiter.done()
        tm.on_armed(True)
        await asyncio.wait_for(waiter, 1.0)

    asyncio.run(scenario())


@pytest.mark.parametrize("yaw", [0.0, 3.0])
def test_attitude_updates_roll_pitch_yaw(yaw: float) -> None:
    tm = TelemetryCache(FakeClock())
    tm.on_attitude(Attitude(0.01, 0.02, yaw))
    assert (tm.roll_rad, tm.pitch_rad, tm.yaw_rad) == (0.01, 0.02, yaw)


def test_px4_boot_offset_is_the_least_receipt_minus_stamp() -> None:
    clock = FakeClock()
    tm = TelemetryCache(clock)
    assert tm.px4_boot() == (None, 0)
    # PX4 booted at daemon time 20.0 s; the samples arrive 8, 2 and 5 ms after their stamps.
    for stamp_s, delay_s in ((10.0, 0.008), (10.1, 0.002), (10.2, 0.005)):
        clock.t_s = 20.0 + stamp_s + delay_s
        tm.on_odometry(round(stamp_s * 1e6))
    offset_s, n = tm.px4_boot()
    assert n == 3 and offset_s == pytest.approx(20.002, abs=1e-9)
    clock.t_s = 40.0  # a PX4 reboot restarts its clock: the offset jumps up, the minimum stays
    tm.on_odometry(1_000_000)
    assert tm.px4_boot() == (pytest.approx(20.002, abs=1e-9), 4)

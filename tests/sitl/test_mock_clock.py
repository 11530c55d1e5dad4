"""The whole mock on an injected fake clock: MAVLink in through the router, physics ticks by
hand, and every time it reports is the clock's (no ``time.monotonic()`` behind its back)."""

from __future__ import annotations

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl.clock import FakeClock
from sitl.commander import PX4_MODES
from sitl.mock_px4 import MockConfig, MockPX4

M = mavlink
DT_S = 0.01
GCS = ("127.0.0.1", 9)  # the discard port: replies go nowhere
VELOCITY_MASK = 0b0000_1001_1100_0111


@pytest.fixture
def rig():
    clock = FakeClock(5000.0)
    mock = MockPX4(MockConfig(api_port=9, camera="off"), clock=clock)
    tx = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    yield mock, clock, tx
    mock.link.close()


def _pack(tx: mavlink.MAVLink, msg) -> bytes:
    buf = msg.pack(tx)
    tx.seq = (tx.seq + 1) % 256
    return buf


def test_time_reads_go_through_the_injected_clock(rig) -> None:
    mock, clock, tx = rig
    assert mock.t0_s == 5000.0 and not mock.kernel_rx_stamps  # stamps need the host clock
    clock.advance(12.345)
    st = mock.status()
    assert st["time_s"] == 5012.345 and st["t0_s"] == 5000.0
    assert mock.telemetry._time_boot_ms() == 12345
    mock.router.receive(_pack(tx, tx.set_position_target_local_ned_encode(
        0, 1, 1, M.MAV_FRAME_LOCAL_NED, VELOCITY_MASK, 0, 0, 0, 0.5, 0, 0, 0, 0, 0, 0, 0)), GCS)
    (row,) = mock.truth.setpoint_dicts()
    assert row["t_s"] == row["t_kernel_s"] == 5012.345
    clock.advance(0.25)
    assert mock.status()["last_setpoint_age_s"] == pytest.approx(0.25)


def test_offboard_loss_timing_on_the_fake_clock(rig) -> None:
    mock, clock, tx = rig
    mock.control("reset", {"position_m": [0, 0, -3], "hovering": True})
    mock.router.receive(_pack(tx, tx.set_position_target_local_ned_encode(
        0, 1, 1, M.MAV_FRAME_LOCAL_NED, VELOCITY_MASK, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)), GCS)
    t_last_s = clock()
    main, sub = PX4_MODES["OFFBOARD"]
    mock.router.receive(_pack(tx, tx.command_long_encode(
        1, 1, M.MAV_CMD_DO_SET_MODE, 0, float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), main, sub,
        0, 0, 0, 0)), GCS)
    assert mock.status()["mode"] == "OFFBOARD"
    loss_t_s = mock.param_server.get("COM_OF_LOSS_T")
    t_s = clock()
    for _ in range(round(2 * loss_t_s / DT_S)):
        t_s = clock.advance(DT_S)
        mock._tick(t_s)
    (change,) = [c for c in mock.truth.mode_changes if c["reason"] == "failsafe: offboard loss"]
    assert change["to"] == "HOLD"  # COM_OBL_RC_ACT 5 in the bundled parameters
    assert loss_t_s < change["t_s"] - t_last_s <= loss_t_s + DT_S + 1e-9
    assert mock.status()["mode"] == "HOLD" and mock.status()["armed"]

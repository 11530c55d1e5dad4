"""The mock stamps each setpoint twice: when it read it (``t_s``, what its failsafes use) and
when it reached its socket (``t_kernel_s``, the kernel's receive timestamp). A setpoint-interval
statistic must measure the sender, not a mock that was busy while the datagram sat queued."""

from __future__ import annotations

import itertools
import socket
import sys
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl.mock_px4 import MockConfig, MockPX4

M = mavlink
VELOCITY_MASK = 0b0000_1001_1100_0111  # 2503: velocity + yaw, what MAVSDK sends


def _setpoint(tx: mavlink.MAVLink, vx: float) -> bytes:
    msg = tx.set_position_target_local_ned_encode(0, 1, 1, M.MAV_FRAME_LOCAL_NED, VELOCITY_MASK,
                                                  0, 0, 0, vx, 0, 0, 0, 0, 0, 0, 0)
    buf = msg.pack(tx)
    tx.seq = (tx.seq + 1) % 256
    return buf


def _send_timed(s: socket.socket, port: int, tx: mavlink.MAVLink,
                vx: float) -> tuple[float, float]:
    """Send one setpoint; the clock before and after the call. On loopback the datagram is
    queued, and stamped, inside sendto, so its stamp lies between the two. (With one clock
    read before the call, a pause of the host between it and the send would look like a late
    stamp; docs/sitl.md has how long these hosts pause.)"""
    t_before = time.monotonic()
    s.sendto(_setpoint(tx, vx), ("127.0.0.1", port))
    return t_before, time.monotonic()


@pytest.fixture
def mock():
    m = MockPX4(MockConfig(api_port=9, camera="off"))  # never started: we drain by hand
    yield m
    m.link.close()


def test_kernel_stamps_measure_the_sender_not_the_busy_reader(mock: MockPX4) -> None:
    """Three setpoints 50 ms apart, all read at once 50 ms after the last (the mock 'busy')."""
    tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=195)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        sent = []
        for k in range(3):
            sent.append(_send_timed(s, mock.mavlink_port, tx, 0.1 * (k + 1)))
            time.sleep(0.05)
        mock._drain()
    rows = mock.truth.setpoint_dicts()
    assert [r["vx_m_s"] for r in rows] == pytest.approx([0.1, 0.2, 0.3])
    read = [r["t_s"] for r in rows]
    kernel = [r["t_kernel_s"] for r in rows]
    assert all(k <= u for k, u in zip(kernel, read, strict=True))
    assert max(read) - min(read) < 0.03  # user-space stamps: all "arrived" together
    if sys.platform.startswith("linux"):
        assert mock.kernel_rx_stamps and mock.counters["rx_unstamped"] == 0
        for k, (t_before, t_after) in zip(kernel, sent, strict=True):
            # the kernel stamp is the send time (1 ms for the realtime-to-monotonic offset)
            assert t_before - 0.001 <= k <= t_after + 0.001
        assert all(b - a >= 0.045 for a, b in itertools.pairwise(kernel))  # ~50 ms, not ~0
        assert read[0] - kernel[0] >= 0.14  # it sat 150 ms in the socket buffer
    else:  # no kernel stamps: the arrival stamp falls back to the read time
        assert kernel == read


def test_failsafe_clock_stays_the_read_time(mock: MockPX4) -> None:
    """COM_OF_LOSS_T and stream freshness judge the setpoint by when the mock acted on it."""
    tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=195)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.sendto(_setpoint(tx, 0.5), ("127.0.0.1", mock.mavlink_port))
        time.sleep(0.05)
        t_before = time.monotonic()
        mock._drain()
    assert mock.commander.setpoint_times[-1] >= t_before
    assert mock.commander.setpoint is not None and mock.commander.setpoint.t_s >= t_before
    assert mock.truth.setpoint_dicts()[-1]["t_kernel_s"] < t_before


def test_delay_fault_arrives_late_by_the_delay(mock: MockPX4) -> None:
    """With the ``delay`` fault the arrival is the kernel stamp plus the delay (the link's
    latency), so a delayed stream's intervals are still the sender's."""
    mock.link.delay_s = 0.1
    tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=195)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        t_before, t_after = _send_timed(s, mock.mavlink_port, tx, 0.5)
        time.sleep(0.02)
        mock._drain()
        assert not mock.truth.setpoint_dicts()
        time.sleep(0.12)
        mock._flush_delayed(time.monotonic())
    (row,) = mock.truth.setpoint_dicts()
    assert t_before + 0.1 - 0.001 <= row["t_kernel_s"] <= t_after + 0.1 + 0.001
    assert row["t_s"] >= row["t_kernel_s"]


def test_stamps_are_live_from_the_first_datagram() -> None:
    """The kernel turns receive timestamps on through deferred work, so a datagram that comes
    right after the option is set is stamped when read (docs/sitl.md: the CI failure this
    was). The mock waits for the stamps to be live before it is used."""
    if not sys.platform.startswith("linux"):
        pytest.skip("kernel receive timestamps are Linux-only here")
    tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=195)
    for _ in range(5):
        m = MockPX4(MockConfig(api_port=9, camera="off"))
        try:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                t_before, t_after = _send_timed(s, m.mavlink_port, tx, 0.1)
                time.sleep(0.03)
                m._drain()
            (row,) = m.truth.setpoint_dicts()
            assert t_before - 0.001 <= row["t_kernel_s"] <= t_after + 0.001
        finally:
            m.link.close()
        time.sleep(0.02)  # the closed socket's share of the kernel's stamping winds down

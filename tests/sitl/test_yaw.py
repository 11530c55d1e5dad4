"""Offboard yaw as PX4 flies it (sitl/flight_model.py's docstring has the PX4 files): the
setpoint's yaw goes to the attitude controller (MC_YAW_P on the yaw error scaled by
MC_YAW_WEIGHT, limited by MC_YAWRATE_MAX; MPC_YAWRAUTO_MAX does not apply in offboard), a yaw
rate is fed forward, a NaN yaw leaves the heading free; the vehicle's yaw rate follows the
attitude controller's rate setpoint late, as PX4's rate loop on SIH (a table from SIH's ULog);
and the telemetry carries the yaw
(ATTITUDE, ATTITUDE_QUATERNION, ODOMETRY, GLOBAL_POSITION_INT's heading; LOCAL_POSITION_NED has
no yaw field)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sitl.flight_model import (
    YAW_RATE_DEAD_TIME_S, YAW_RATE_LAG_TAU_S, FlightModel, Setpoint, wrap_pi,
)
from tests.sitl.test_mock_mavlink import YAW_RATE_MASK, Client, _set_mode_params

M = mavlink
DT_S = 0.01
PX4 = {"MC_YAW_P": 2.8, "MC_YAW_WEIGHT": 0.4, "MC_YAWRATE_MAX": 200.0, "MPC_YAWRAUTO_MAX": 45.0}
#: LOCAL_NED velocity and yaw (position, acceleration and yaw rate ignored)
VEL_YAW_MASK = 0b1000_1100_0111


def _model(**params: float) -> FlightModel:
    values = {**PX4, **params}
    f = FlightModel(DT_S, lambda name, default=0.0: float(values.get(name, default)))
    f.reset(np.array([0.0, 0.0, -3.0]), values)
    f.armed = True
    return f


def _fly(f: FlightModel, sp: Setpoint, steps: int) -> list[float]:
    """Offboard steps with ``sp`` (as the commander flies it); the attitude controller's yaw
    rate setpoint of each."""
    rates = []
    for _ in range(steps):
        cmd = f.offboard_command(sp)
        ff = None if math.isnan(sp.yaw_rate_rad_s) else sp.yaw_rate_rad_s
        f.step(cmd, ff, offboard=True)
        rates.append(f.yaw_rate_sp_rad_s)
    return rates


def _sp(yaw_rad: float = math.nan, yaw_rate_rad_s: float = math.nan) -> Setpoint:
    return Setpoint(0.0, np.full(3, math.nan), np.zeros(3), yaw_rad, yaw_rate_rad_s)


def test_a_yaw_step_is_rate_limited_then_settles_with_mc_yaw_p() -> None:
    f = _model()
    rates = _fly(f, _sp(yaw_rad=math.pi / 2), 1)
    # 90 deg of error: (2.8 / 0.4) 2 sin(0.4 * 45 deg) = 4.33 rad/s, over MC_YAWRATE_MAX
    assert rates[0] == pytest.approx(math.radians(200.0))
    assert f.attitude_yaw_rate(math.pi / 2) == pytest.approx(7.0 * 2 * math.sin(0.1 * math.pi))
    _fly(f, _sp(yaw_rad=math.pi / 2), 300)
    err = wrap_pi(math.pi / 2 - f.yaw_rad)
    # Small errors: the rate setpoint is MC_YAW_P times the error.
    err_before = err + f.yaw_rate_rad_s * DT_S  # the error the last step's setpoint was made from
    assert abs(err) < 0.2 and f.yaw_rate_sp_rad_s == pytest.approx(2.8 * err_before, rel=0.01)
    _fly(f, _sp(yaw_rad=math.pi / 2), 1000)
    assert f.yaw_rad == pytest.approx(math.pi / 2, abs=1e-4)


def test_mpc_yawrauto_max_does_not_limit_offboard_but_mc_yawrate_max_does() -> None:
    slow_auto = _model(MPC_YAWRAUTO_MAX=10.0)
    assert _fly(slow_auto, _sp(yaw_rad=1.0), 1)[0] > math.radians(100.0)
    capped = _model(MC_YAWRATE_MAX=30.0)
    assert _fly(capped, _sp(yaw_rad=1.0), 1)[0] == pytest.approx(math.radians(30.0))
    # The other modes (a yaw target outside offboard) keep the auto tasks' limit.
    auto = _model(MPC_YAWRAUTO_MAX=10.0)
    auto.yaw_target_rad = 1.0
    auto.step(np.zeros(3), None)
    assert auto.yaw_rate_rad_s == pytest.approx(math.radians(10.0))


def test_the_weight_rescales_large_errors_only() -> None:
    f = _model(MC_YAWRATE_MAX=1000.0)
    assert f.attitude_yaw_rate(0.01) == pytest.approx(2.8 * 0.01, rel=1e-4)
    full = _model(MC_YAW_WEIGHT=1.0, MC_YAWRATE_MAX=1000.0)
    assert full.attitude_yaw_rate(math.pi / 2) == pytest.approx(2.8 * 2 * math.sin(math.pi / 4))
    assert _model(MC_YAW_WEIGHT=0.0).attitude_yaw_rate(1.0) == 0.0


def test_a_nan_yaw_leaves_the_heading_free_and_a_yaw_rate_is_fed_forward() -> None:
    f = _model()
    _fly(f, _sp(yaw_rad=1.0), 40)
    assert 0.0 < f.yaw_rad < 1.0
    # No yaw in the setpoint: PX4 takes the current heading as the setpoint, so the rate
    # setpoint is 0 at once (no turn on to the old target); the vehicle's rate dies out.
    assert _fly(f, _sp(), 300) == [0.0] * 300 and abs(f.yaw_rate_rad_s) < 1e-3
    yaw_then = f.yaw_rad
    assert _fly(f, _sp(), 10) == [0.0] * 10 and abs(f.yaw_rad - yaw_then) < 1e-4
    # A yaw rate alone is flown as it is, late by the rate loop's dead time and lag.
    assert _fly(f, _sp(yaw_rate_rad_s=0.3), 300)[-1] == pytest.approx(0.3)
    assert f.yaw_rate_rad_s == pytest.approx(0.3, rel=1e-3)
    assert f.yaw_rad == pytest.approx(
        yaw_then + 0.3 * (3.0 - YAW_RATE_DEAD_TIME_S - YAW_RATE_LAG_TAU_S), abs=0.3 * DT_S)
    # A yaw and a yaw rate: the rate is added to the P term (and the sum limited).
    g = _model()
    _fly(g, _sp(yaw_rad=0.0, yaw_rate_rad_s=0.5), 1)
    assert g.yaw_rate_sp_rad_s == pytest.approx(0.5)
    big = _model()
    assert _fly(big, _sp(yaw_rad=0.5, yaw_rate_rad_s=3.0), 1)[0] == pytest.approx(
        math.radians(200.0))


#: PX4 SIH's yaw step (docs/sitl.md, "Contract v2 on the real SIH"): slalom seed 1 on the SIH,
#: its last turn in offboard, from its ULog. The attitude setpoint's yaw (vehicle_attitude_setpoint,
#: deg) as logged, from t = -0.6 s; the daemon's 90 deg/s turn of 18 deg starts at t = 0 and then
#: holds. The vehicle's yaw (vehicle_attitude, deg) was 4.52 at t = -0.6 s, turning at 1.3 deg/s.
SIH_YAW_SP_T_S = np.array([-0.600, -0.544, -0.496, -0.448, -0.400, -0.344, -0.296, -0.248, -0.200,
                           -0.144, -0.096, -0.048, 0.000, 0.048, 0.104, 0.152])
SIH_YAW_SP_DEG = np.array([6.32, 6.33, 6.38, 6.43, 6.56, 6.73, 6.91, 7.13, 7.35, 7.56, 7.75, 7.88,
                           12.38, 16.88, 21.38, 25.88])
SIH_YAW_T_S = np.array([0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.2])
SIH_YAW_DEG = np.array([7.63, 8.85, 10.76, 13.31, 16.59, 20.03, 23.08, 25.99, 28.13, 30.59])


def test_a_yaw_step_follows_px4_sih() -> None:
    """The setpoints replayed into the model as PX4 held them: the yaw within 1.5 deg of SIH's
    (an instantaneous rate loop, the mock's old one, is 7 deg ahead: 12.0 deg at 0.2 s), and it
    overshoots the setpoint as SIH did."""
    f = _model()
    f.yaw_rad = math.radians(4.52)
    t_s = np.round(np.arange(-0.6, 1.2 + DT_S / 2, DT_S), 6)
    yaw_deg = []
    for t in t_s:
        sp_deg = SIH_YAW_SP_DEG[np.searchsorted(SIH_YAW_SP_T_S, t + 1e-9, side="right") - 1]
        _fly(f, _sp(yaw_rad=math.radians(sp_deg)), 1)
        yaw_deg.append(math.degrees(f.yaw_rad))
    got = np.interp(SIH_YAW_T_S, t_s + DT_S, yaw_deg)  # the yaw at the end of each step
    assert np.abs(got - SIH_YAW_DEG).max() < 1.5, np.round(got, 2)
    assert got[-1] > SIH_YAW_SP_DEG[-1] + 2.0


# --- through MAVLink ----------------------------------------------------------------------------


@pytest.fixture
def client(mock):
    c = Client(mock.api_port, mock.mock.mavlink_port)
    yield c
    c.close()


def _latest(client: Client, mtype: str) -> object:
    """The newest ``mtype`` message: the socket's backlog read through first (the streams kept
    arriving while the test was sending); quickly, before the offboard loss (COM_OF_LOSS_T)."""
    got = [m for _t, m in client.recv(0.15, {mtype})]
    assert got, f"no {mtype}"
    return got[-1]


def _offboard(client: Client, mask: int, yaw: float, yaw_rate: float, duration_s: float) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < duration_s:
        client.send(client.tx.set_position_target_local_ned_encode(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, mask, 0, 0, 0, 0, 0, 0, 0, 0, 0, yaw, yaw_rate))
        time.sleep(0.05)


@pytest.mark.integration
def test_the_setpoints_yaw_is_flown_and_reported(client, mock):
    mock.ctl.reset(position_m=[0, 0, -3], hovering=True)
    _offboard(client, VEL_YAW_MASK, 0.0, 0.0, 0.3)
    ack = client.command(M.MAV_CMD_DO_SET_MODE, *_set_mode_params("OFFBOARD"))
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    _offboard(client, VEL_YAW_MASK, 0.0, 0.0, 0.3)
    # Turn to east: the rate setpoint at first at MC_YAWRATE_MAX (200 deg/s), PX4's limit in
    # offboard; the vehicle's rate (ATTITUDE) follows it late, and overshoots: 6 s to settle.
    client.send(client.tx.set_position_target_local_ned_encode(
        0, 1, 1, M.MAV_FRAME_LOCAL_NED, VEL_YAW_MASK, 0, 0, 0, 0, 0, 0, 0, 0, 0, math.pi / 2, 0))
    att = client.wait("ATTITUDE", 1.0, lambda m: m.yawspeed > 1.0)
    assert att is not None and att.yawspeed < math.radians(200.0)
    _offboard(client, VEL_YAW_MASK, math.pi / 2, 0.0, 6.0)
    # (still settling: within 0.3 deg)
    assert mock.ctl.status()["yaw_rad"] == pytest.approx(math.pi / 2, abs=5e-3)
    att = _latest(client, "ATTITUDE")
    assert att.yaw == pytest.approx(math.pi / 2, abs=5e-3)
    assert _latest(client, "GLOBAL_POSITION_INT").hdg == pytest.approx(9000, abs=30)
    w, x, y, z = _latest(client, "ODOMETRY").q
    assert math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)) == pytest.approx(
        math.pi / 2, abs=5e-3)
    aq = _latest(client, "ATTITUDE_QUATERNION")  # what MAVSDK's attitude telemetry reads
    w, x, y, z = aq.q1, aq.q2, aq.q3, aq.q4
    assert math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)) == pytest.approx(
        math.pi / 2, abs=5e-3)
    # A yaw rate alone (yaw ignored): flown, up to MC_YAWRATE_MAX. (The reads above outlasted
    # COM_OF_LOSS_T: offboard again first.)
    _offboard(client, YAW_RATE_MASK, 0.0, 0.4, 0.2)
    ack = client.command(M.MAV_CMD_DO_SET_MODE, *_set_mode_params("OFFBOARD"))
    assert ack is not None and ack.result == M.MAV_RESULT_ACCEPTED
    _offboard(client, YAW_RATE_MASK, 0.0, 0.4, 2.0)
    assert _latest(client, "ATTITUDE").yawspeed == pytest.approx(0.4, rel=0.01)
    _offboard(client, YAW_RATE_MASK, 0.0, 5.0, 2.0)
    assert _latest(client, "ATTITUDE").yawspeed == pytest.approx(math.radians(200.0), rel=0.01)

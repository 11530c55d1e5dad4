"""The mock's flight model stepped on its fixed ``dt_s`` (no clock, no sockets): ground contact,
free fall, lift-off, yaw, the P loops' limits, the drift fault and ``VehicleBatch.set_limits``."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.flight_model import FlightModel, Setpoint
from sitl.world import GRAVITY_M_S2

DT_S = 0.01
PARAMS = {"MPC_XY_VEL_MAX": 5.0, "MPC_Z_VEL_MAX_UP": 3.0, "MPC_Z_VEL_MAX_DN": 1.5,
          "MPC_XY_CRUISE": 4.0, "MPC_ACC_HOR": 3.0, "MPC_YAWRAUTO_MAX": 45.0,
          "MPC_LAND_SPEED": 0.7, "RTL_RETURN_ALT": 5.0}


def _model(pos_m: tuple[float, float, float], armed: bool, **params: float) -> FlightModel:
    values = {**PARAMS, **params}
    f = FlightModel(DT_S, lambda name, default=0.0: float(values.get(name, default)))
    f.reset(np.array(pos_m, dtype=float), values)
    f.armed = armed
    return f


def _setpoint(vel_m_s=(math.nan,) * 3, pos_m=(math.nan,) * 3, yaw_rad=math.nan,
              yaw_rate_rad_s=math.nan) -> Setpoint:
    return Setpoint(0.0, np.array(pos_m, dtype=float), np.array(vel_m_s, dtype=float),
                    yaw_rad, yaw_rate_rad_s)


def test_disarmed_in_the_air_falls_and_touches_down_once() -> None:
    f = _model((1.0, 2.0, -2.0), armed=False)
    touchdowns: list[int] = []
    for k in range(1, 201):
        _lifted, touched = f.step(None, None)
        if touched:
            touchdowns.append(k)
        if k == 30:
            assert f.velocity_m_s[2] == pytest.approx(GRAVITY_M_S2 * 0.3)
    (k_down,) = touchdowns
    assert abs(k_down * DT_S - math.sqrt(2 * 2.0 / GRAVITY_M_S2)) <= 2 * DT_S
    assert f.landed and f.position_m.tolist() == [1.0, 2.0, 0.0]
    assert f.velocity_m_s.tolist() == [0, 0, 0]


def test_only_a_clear_climb_command_lifts_off() -> None:
    f = _model((0, 0, 0), armed=True)
    for _ in range(50):
        assert f.step(np.array([0.0, 0.0, -0.05]), None) == (False, False)
    assert f.landed and f.position_m[2] == 0.0
    assert f.step(np.array([0.0, 0.0, -1.0]), None) == (True, False)
    for _ in range(100):
        f.step(np.array([0.0, 0.0, -1.0]), None)
    assert not f.landed and f.position_m[2] < -0.3


def test_yaw_follows_its_target_at_most_at_mpc_yawrauto_max() -> None:
    f = _model((0, 0, -3), armed=True)
    f.yaw_target_rad = math.pi / 2
    f.step(np.zeros(3), None)
    assert f.yaw_rate_rad_s == pytest.approx(math.radians(45.0))
    for _ in range(500):
        f.step(np.zeros(3), None)
    assert f.yaw_rad == pytest.approx(math.pi / 2, abs=1e-3)


def test_an_offboard_yaw_rate_is_flown_clamped_and_never_on_the_ground() -> None:
    f = _model((0, 0, -3), armed=True)
    f.step(np.zeros(3), 0.2)
    # The attitude controller's rate setpoint (the vehicle's rate follows it late: test_yaw.py).
    assert f.yaw_rate_sp_rad_s == pytest.approx(0.2) and f.yaw_target_rad == 0.0
    # Offboard is limited by the attitude controller's MC_YAWRATE_MAX (PX4's default 200 deg/s),
    # not by MPC_YAWRAUTO_MAX, which only the auto flight tasks apply.
    f.step(np.zeros(3), 5.0)
    assert f.yaw_rate_sp_rad_s == pytest.approx(math.radians(200.0))
    f = _model((0, 0, -3), armed=True, MC_YAWRATE_MAX=30.0)
    f.step(np.zeros(3), 5.0)
    assert f.yaw_rate_sp_rad_s == pytest.approx(math.radians(30.0))
    ground = _model((0, 0, 0), armed=True)
    ground.step(np.zeros(3), 0.5)
    assert ground.yaw_rate_rad_s == 0.0 and ground.yaw_rad == 0.0


def test_position_loop_limits() -> None:
    f = _model((0, 0, -3), armed=True)
    v = f.goto(np.array([100.0, 0.0, -3.0]))
    assert v[0] == pytest.approx(4.0)  # MPC_XY_CRUISE
    assert f.goto(np.array([100.0, 0.0, -3.0]), xy_max_m_s=math.inf)[0] == pytest.approx(5.0)
    assert f.goto(np.array([0.0, 0.0, 50.0]))[2] == pytest.approx(1.5)  # MPC_Z_VEL_MAX_DN
    assert f.takeoff_command(np.array([0.0, 0.0, -50.0]))[2] == pytest.approx(-1.5)  # TKO default
    assert f.land_command(np.array([0.0, 0.0, -3.0]))[2] == pytest.approx(0.7)


def test_offboard_command_mixes_position_and_velocity_axes() -> None:
    f = _model((0, 0, -3), armed=True)
    cmd = f.offboard_command(_setpoint(vel_m_s=(1.0, math.nan, math.nan),
                                       pos_m=(math.nan, 2.0, -3.0), yaw_rad=0.5))
    assert cmd[0] == pytest.approx(1.0) and cmd[1] == pytest.approx(2.0) and cmd[2] == 0.0
    assert f.yaw_target_rad == 0.5
    assert f.offboard_command(None).tolist() == [0.0, 0.0, 0.0]


def test_rtl_climbs_first_then_flies_home_then_descends() -> None:
    far = _model((10.0, 0, -1.0), armed=True)
    assert far.rtl_command()[0] == pytest.approx(0.0) and far.rtl_command()[2] < 0
    high = _model((10.0, 0, -5.0), armed=True)
    assert high.rtl_command()[0] < 0 and high.rtl_command()[2] == pytest.approx(0.0)
    home = _model((0.1, 0, -5.0), armed=True)
    assert home.rtl_command()[2] == pytest.approx(0.7)


def test_drift_moves_only_the_reported_position() -> None:
    f = _model((0, 0, -3), armed=True)
    f.drift_m_s = np.array([0.5, 0.0, 0.0])
    for _ in range(100):
        f.step(np.zeros(3), None)
    assert f.reported_position_m[0] - f.position_m[0] == pytest.approx(0.5)
    assert f.reported_velocity_m_s[0] - f.velocity_m_s[0] == pytest.approx(0.5)


@pytest.mark.parametrize("acc_m_s2", [0.5, 1.0])
def test_set_limits_changes_the_limits_in_flight(acc_m_s2: float) -> None:
    limits = {**PARAMS, "MPC_ACC_HOR": acc_m_s2, "MPC_XY_VEL_MAX": 2.0}
    f, ref = _model((0, 0, -3), armed=True), _model((0, 0, -3), armed=True)
    f.set_limits(limits)
    ref.set_limits(limits)
    v_prev, dv_max = 0.0, 0.0
    for _ in range(1000):
        f.step(np.array([10.0, 0.0, 0.0]), None)
        ref.step(np.array([2.0, 0.0, 0.0]), None)
        dv_max = max(dv_max, f.velocity_m_s[0] - v_prev)
        v_prev = f.velocity_m_s[0]
    assert dv_max == pytest.approx(acc_m_s2 * DT_S)  # MPC_ACC_HOR binds, and no more
    assert f.velocity_m_s[0] == pytest.approx(ref.velocity_m_s[0])  # 10 m/s clamped to 2
    assert f.vehicle.base.vel_max_h_m_s == 2.0

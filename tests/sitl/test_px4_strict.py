"""The mock as strict as PX4 (issue 14, item 2), on a fake clock: the land detector's
hysteresis, spool-up and the take-off ramp, home at arming, NaN setpoints, the manual modes.
docs/sitl.md ("How the mock follows PX4") names the PX4 source behind each."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.land_detector import RAMPUP, Hysteresis
from sitl.setpoint import LAST_VALID_S
from tests.sitl.test_commander import DT_S, VELOCITY_MASK, Rig, _arm

from pymavlink.dialects.v20 import common as mavlink  # isort: skip

M = mavlink
NAN = math.nan
# velocity + yaw rate; position, acceleration and yaw ignored
VEL_RATE_MASK = 0b0101_1100_0111


def _send(rig: Rig, vel: tuple[float, float, float], mask: int = VELOCITY_MASK,
          frame: int = M.MAV_FRAME_LOCAL_NED) -> bool:
    tx = M.MAVLink(None, srcSystem=1, srcComponent=195)
    msg = tx.set_position_target_local_ned_encode(0, 1, 1, frame, mask, 0, 0, 0, *vel, 0, 0, 0,
                                                  0, 0)
    return rig.cmd.on_setpoint(msg, rig.clock())


def _fly(rig: Rig, duration_s: float, vel: tuple[float, float, float],
         every_s: float = 0.05) -> None:
    """Tick for ``duration_s``, sending ``vel`` every ``every_s`` (MAVSDK's 20 Hz re-send)."""
    n_every = max(1, round(every_s / DT_S))
    for i in range(round(duration_s / DT_S)):
        if i % n_every == 0:
            _send(rig, vel)
        rig.clock.advance(DT_S)
        rig.cmd.step(rig.clock())


def _offboard_takeoff_climb_m(wait_for_mode_s: float) -> float:
    """The issue's flow: arm on the ground, -1 m/s up, start offboard, wait for OFFBOARD (the
    next 1 Hz heartbeat: 0..1 s), sleep 3 s; the height climbed."""
    rig = Rig()
    _arm(rig)
    rig.run(0.05)  # MAVSDK's arm() returns on the ACK
    assert _send(rig, (0.0, 0.0, -1.0))
    assert rig.cmd.request_mode("OFFBOARD", "test", rig.clock()) == M.MAV_RESULT_ACCEPTED
    _fly(rig, wait_for_mode_s + 3.0, (0.0, 0.0, -1.0))
    return float(-rig.flight.position_m[2])


# --- the hysteresis primitive ---------------------------------------------------------------
def test_hysteresis_needs_the_request_held_for_its_time_and_restarts_when_dropped() -> None:
    h = Hysteresis(False, time_from_false_s=0.3)
    assert not h.update(True, 0.0)
    assert not h.update(True, 0.29)
    assert not h.update(False, 0.295)  # dropped: the wait restarts
    assert not h.update(True, 0.3)
    assert not h.update(True, 0.59)
    assert h.update(True, 0.6)
    assert not h.update(False, 0.6)  # no time from true: at once


# --- land detector -----------------------------------------------------------------------
def test_touchdown_under_descent_is_landed_after_three_stages() -> None:
    rig = Rig(pos_m=(0, 0, -0.3), hovering=True)
    rig.cmd.cmd_land((), rig.clock())
    t_touch = None
    for _ in range(round(3.0 / DT_S)):
        rig.run(DT_S)
        if t_touch is None and rig.flight.landed:
            t_touch = rig.clock()
        if rig.cmd.landed:
            break
    assert t_touch is not None and rig.cmd.landed
    # PX4's land_detection_time, 1 s, split over the three stages
    assert rig.clock() - t_touch == pytest.approx(1.0, abs=2 * DT_S)
    # the ground station's view follows the detector, not the touchdown
    landed_ev = [e for e in rig.truth.events if e["kind"] == "landed"]
    assert len(landed_ev) == 1


def test_a_vehicle_set_down_in_offboard_without_a_descent_is_never_landed() -> None:
    """PX4 needs a commanded descent for ground contact (before maybe-landed): an offboard
    vz = 0 on the ground keeps hover thrust, so PX4 keeps the vehicle "in air" and armed."""
    rig = Rig(pos_m=(0, 0, -0.2), hovering=True)
    _send(rig, (0.0, 0.0, 0.5))
    assert rig.cmd.request_mode("OFFBOARD", "test", rig.clock()) == M.MAV_RESULT_ACCEPTED
    while not rig.flight.landed:  # touch down under the descent, then stop asking for it
        _fly(rig, DT_S, (0.0, 0.0, 0.5), every_s=DT_S)
    _fly(rig, 4.0, (0.0, 0.0, 0.0))
    assert not rig.cmd.landed and rig.cmd.armed
    _fly(rig, 1.1, (0.0, 0.0, 0.5))  # now a descent is asked for: landed 1 s later
    assert rig.cmd.landed


def test_disarm_is_denied_until_the_detector_says_landed() -> None:
    rig = Rig(pos_m=(0, 0, -0.2), hovering=True)
    rig.cmd.cmd_land((), rig.clock())
    while not rig.flight.landed:
        rig.run(DT_S)
    assert rig.cmd.cmd_arm_disarm((0.0, 0, 0, 0, 0, 0, 0), rig.clock()) == M.MAV_RESULT_DENIED
    rig.run(1.0 + 2 * DT_S)
    assert rig.cmd.cmd_arm_disarm((0.0, 0, 0, 0, 0, 0, 0), rig.clock()) == M.MAV_RESULT_ACCEPTED


# --- spool-up and the take-off ramp --------------------------------------------------------
def test_offboard_takeoff_from_the_ground_comes_close_to_real_px4_sih() -> None:
    """Real PX4 SIH climbed 0.97 m in the issue's flow (one run); the mock without spool-up
    and ramp climbed 3.61 m. The wait for OFFBOARD is the heartbeat's phase (0..1 s), so the
    climb depends on it; a full 1 s wait comes within 0.15 m of the real number."""
    climbs = [_offboard_takeoff_climb_m(w) for w in (0.0, 0.5, 1.0)]
    assert climbs == sorted(climbs)
    assert climbs[-1] == pytest.approx(0.97, abs=0.15)
    assert all(c < 1.2 for c in climbs)  # never near the old 3.61 m


def test_nothing_moves_before_the_spool_up_and_the_ramp_starts_at_zero_thrust() -> None:
    rig = Rig(COM_SPOOLUP_TIME=1.0, MPC_TKO_RAMP_T=3.0)
    _arm(rig)
    _send(rig, (0.0, 0.0, -3.0))
    rig.cmd.request_mode("OFFBOARD", "test", rig.clock())
    _fly(rig, 0.99, (0.0, 0.0, -3.0))
    assert rig.cmd.ground.takeoff.state < RAMPUP and rig.flight.position_m[2] == 0.0
    _fly(rig, 0.05, (0.0, 0.0, -3.0))
    assert rig.cmd.ground.takeoff.state == RAMPUP
    # the upward limit starts at -g / MPC_Z_VEL_P_ACC (zero thrust) and rises over the ramp:
    # lift-off when it turns positive, 2.45 / (2.45 + 3) of the ramp in
    t_ramp = rig.clock()
    while rig.flight.landed:
        _fly(rig, DT_S, (0.0, 0.0, -3.0))
    assert rig.clock() - t_ramp == pytest.approx(3.0 * 2.4517 / 5.4517, abs=0.1)
    assert not rig.cmd.landed  # the land detector saw the thrust rise


def test_auto_takeoff_also_spools_up_and_ramps() -> None:
    rig = Rig()
    _arm(rig)
    rig.cmd.cmd_takeoff((0, 0, 0, 0, 0, 0, NAN), rig.clock())
    rig.run(2.0)
    assert rig.flight.position_m[2] == 0.0  # 1 s spool-up, then 1.9 s of ramp before lift-off
    rig.run(8.0)
    assert rig.cmd.mode == "HOLD" and rig.flight.position_m[2] == pytest.approx(-2.5, abs=0.15)


def test_every_arm_spools_up_again() -> None:
    rig = Rig(pos_m=(0, 0, -0.3), hovering=True)
    rig.cmd.cmd_land((), rig.clock())
    rig.run(4.0)  # down, detected, auto-disarmed
    assert not rig.cmd.armed
    rig.run(0.1)
    _arm(rig)
    rig.cmd.cmd_takeoff((0, 0, 0, 0, 0, 0, NAN), rig.clock())
    rig.run(0.9)
    assert rig.cmd.ground.takeoff.state < RAMPUP and rig.flight.position_m[2] == 0.0


# --- home ----------------------------------------------------------------------------------
def test_home_is_set_again_at_arming_and_rtl_returns_there() -> None:
    rig = Rig(pos_m=(6.0, -2.0, -0.3), hovering=True)
    assert rig.cmd.home_m.tolist() == [0.0, 0.0, 0.0]  # the boot home
    rig.cmd.cmd_land((), rig.clock())
    rig.run(6.0)  # lands, auto-disarms
    assert not rig.cmd.armed and rig.cmd.home_m.tolist() == [0.0, 0.0, 0.0]
    _arm(rig)
    assert rig.cmd.home_m == pytest.approx([6.0, -2.0, 0.0], abs=0.05)
    assert [e["kind"] for e in rig.truth.events][-2:] == ["armed", "home"]
    rig.cmd.cmd_takeoff((0, 0, 0, 0, 0, 0, NAN), rig.clock())
    rig.run(9.0)
    _send(rig, (3.0, 0.0, 0.0))
    rig.cmd.request_mode("OFFBOARD", "test", rig.clock())
    _fly(rig, 2.0, (3.0, 0.0, 0.0))
    rig.cmd.cmd_rtl((), rig.clock())
    rig.run(25.0)
    assert rig.flight.position_m[:2] == pytest.approx([6.0, -2.0], abs=0.35)


# --- NaN setpoints ------------------------------------------------------------------------
def test_a_nan_velocity_component_flies_the_last_valid_setpoint_then_stops() -> None:
    rig = Rig(pos_m=(0, 0, -3), hovering=True)
    _send(rig, (1.0, 0.0, 0.0))
    rig.cmd.request_mode("OFFBOARD", "test", rig.clock())
    _fly(rig, 2.0, (1.0, 0.0, 0.0))
    assert _send(rig, (1.0, 0.0, NAN))  # vz NaN with its bit clear: "not set", accepted
    last_valid = rig.cmd.last_valid
    assert last_valid is not None and last_valid.vel_m_s.tolist() == [1.0, 0.0, 0.0]
    # for 200 ms after the last valid setpoint PX4 flies it on ...
    while rig.clock() + DT_S < last_valid.t_s + LAST_VALID_S:
        rig.clock.advance(DT_S)
        rig.cmd.step(rig.clock())
        assert rig.cmd.flown is not None and rig.cmd.flown.vel_m_s.tolist() == [1.0, 0.0, 0.0]
    for _ in range(2):
        rig.clock.advance(DT_S)
        rig.cmd.step(rig.clock())
    # ... then its failsafe setpoint: "stop and wait", not vz = 0 with vx flown on
    assert rig.cmd.flown.vel_m_s.tolist() == [0.0, 0.0, 0.0]
    assert rig.cmd.mode == "OFFBOARD"  # still a live offboard signal


def test_nan_rules_per_component() -> None:
    rig = Rig(pos_m=(0, 0, -3), hovering=True)
    assert _send(rig, (NAN, 1.0, 0.0))  # accepted, but x without y is not a valid input
    assert not _send(rig, (NAN, NAN, NAN))  # no velocity, no position: refused
    assert rig.said.texts[-1][1] == "SET_POSITION_TARGET_LOCAL_NED invalid"
    assert not _send(rig, (0.0, 0.0, 0.0), mask=VEL_RATE_MASK | 0b111000)  # yaw rate only
    from sitl.setpoint import setpoint_valid
    assert _send(rig, (NAN, 1.0, 0.0)) and not setpoint_valid(rig.cmd.setpoint)
    assert _send(rig, (1.0, 1.0, NAN)) and not setpoint_valid(rig.cmd.setpoint)
    # a body-frame velocity is all or nothing: a NaN in vx spoils north and east
    assert _send(rig, (NAN, 1.0, 0.0), frame=M.MAV_FRAME_BODY_NED)
    assert np.isnan(rig.cmd.setpoint.vel_m_s[:2]).all()


# --- manual modes: an operator's takeover ----------------------------------------------------
def test_operator_takeover_to_altctl_and_stabilized() -> None:
    rig = Rig(pos_m=(0, 0, -8), hovering=True)
    _send(rig, (2.0, 0.0, 0.5))
    rig.cmd.request_mode("OFFBOARD", "test", rig.clock())
    _fly(rig, 2.0, (2.0, 0.0, 0.5))
    assert rig.cmd.request_mode("STABILIZED", "test", rig.clock()) \
        == M.MAV_RESULT_TEMPORARILY_REJECTED  # no RC: not over MAVLink
    rig.cmd.set_mode("STABILIZED", "operator", rig.clock())
    v0 = rig.flight.velocity_m_s
    rig.run(0.5)
    # centred sticks: nothing holds position or altitude, it coasts on (slowing)
    v1 = rig.flight.velocity_m_s
    assert 0.5 < v1[0] < v0[0] and v1[2] > 0.3  # still descending
    rig.cmd.set_mode("ALTCTL", "operator", rig.clock())
    z0 = rig.flight.position_m[2]
    rig.run(2.0)
    assert abs(rig.flight.velocity_m_s[2]) < 0.1 and rig.flight.velocity_m_s[0] > 0.2
    assert rig.flight.position_m[2] == pytest.approx(z0, abs=0.3)  # altitude held

"""The commander's rules (modes, arming, offboard, failsafes, geofence) driven by ``now_s`` on
a fake clock: no sockets, no threads. The flight model under it is the real one."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from onboard.course import load_course
from sitl.clock import FakeClock
from sitl.commander import FORCE_DISARM_MAGIC, NO_RC_FALLBACK_DELAY_S, PX4_MODES, Commander
from sitl.flight_model import FlightModel
from sitl.ground_truth import GroundTruth
from sitl.world import sample_gates

M = mavlink
DT_S = 1 / 128  # exact in binary: tick times add up without rounding
VELOCITY_MASK = 0b0000_1001_1100_0111  # velocity + yaw, what MAVSDK sends
BOOT = {"COM_OF_LOSS_T": 0.5, "COM_OBL_RC_ACT": 5, "COM_DISARM_LAND": 2.0,
        "COM_DISARM_PRFLT": 10.0, "MIS_TAKEOFF_ALT": 2.5, "MPC_XY_VEL_MAX": 5.0}


class Announcements:
    """The commander's only channel to the ground: STATUSTEXT (heartbeats are the telemetry's
    constant 1 Hz stream, never the commander's)."""

    def __init__(self) -> None:
        self.texts: list[tuple[float, str]] = []

    def statustext(self, severity: int, text: str, now_s: float) -> None:
        self.texts.append((now_s, text))


class Rig:
    """A commander over a real flight model, its parameters a plain dict."""

    def __init__(self, pos_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
                 hovering: bool = False, **params: float) -> None:
        self.params = {**BOOT, **params}
        self.clock = FakeClock(100.0)
        course = load_course(None)
        self.truth = GroundTruth(course, sample_gates(course, np.random.default_rng(0), 1),
                                 self.clock())
        self.flight = FlightModel(DT_S, self.param)
        self.flight.reset(np.array(pos_m), self.params)
        self.said = Announcements()
        self.cmd = Commander(self.flight, self.param, self.truth, self.said, home_alt_m=488.0)
        self.cmd.reset(self.clock(), hovering=hovering)

    def param(self, name: str, default: float = 0.0) -> float:
        return float(self.params.get(name, default))

    def setpoint(self, vx: float = 0.0, frame: int = M.MAV_FRAME_LOCAL_NED,
                 mask: int = VELOCITY_MASK) -> bool:
        tx = M.MAVLink(None, srcSystem=1, srcComponent=195)
        msg = tx.set_position_target_local_ned_encode(0, 1, 1, frame, mask, 0, 0, 0, vx, 0, 0,
                                                      0, 0, 0, 0, 0)
        return self.cmd.on_setpoint(msg, self.clock())

    def run(self, duration_s: float, stream: bool = False) -> None:
        """Tick for ``duration_s`` (a setpoint every tick if ``stream``)."""
        for _ in range(round(duration_s / DT_S)):
            self.clock.advance(DT_S)
            if stream:
                self.setpoint()
            self.cmd.step(self.clock())

    def modes(self) -> list[tuple[str, str]]:
        return [(c["to"], c["reason"]) for c in self.truth.mode_changes]

    def set_mode_params(self, name: str) -> tuple[float, ...]:
        main, sub = PX4_MODES[name]
        return (float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), main, sub, 0, 0, 0, 0)


def _arm(rig: Rig, on: bool = True, force: bool = False) -> int:
    p = (1.0 if on else 0.0, FORCE_DISARM_MAGIC if force else 0.0, 0, 0, 0, 0, 0)
    return rig.cmd.cmd_arm_disarm(p, rig.clock())


def test_offboard_switch_needs_a_setpoint_younger_than_half_a_second() -> None:
    rig = Rig(pos_m=(0, 0, -3), hovering=True)
    assert rig.cmd.cmd_set_mode(rig.set_mode_params("OFFBOARD"), rig.clock()) \
        == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert rig.said.texts[-1][1] == "Switching to Offboard is currently not possible"
    assert rig.setpoint()
    rig.clock.advance(0.51)
    assert rig.cmd.request_mode("OFFBOARD", "test", rig.clock()) \
        == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert rig.setpoint()
    rig.clock.advance(0.49)
    assert rig.cmd.request_mode("OFFBOARD", "test", rig.clock()) == M.MAV_RESULT_ACCEPTED
    assert rig.cmd.mode == "OFFBOARD"


def test_arming_while_offboard_selected_needs_the_stream() -> None:
    rig = Rig()
    rig.setpoint()
    rig.cmd.set_mode("OFFBOARD", "operator", rig.clock())
    rig.clock.advance(0.6)
    assert _arm(rig) == M.MAV_RESULT_DENIED and not rig.cmd.armed
    assert rig.said.texts[-1][1] == "Arming denied: offboard signal lost"
    rig.setpoint()
    assert _arm(rig) == M.MAV_RESULT_ACCEPTED and rig.cmd.armed
    assert [e["kind"] for e in rig.truth.events[-2:]] == ["armed", "home"]  # home at arming


def test_disarm_in_the_air_needs_the_force_magic() -> None:
    rig = Rig(pos_m=(0, 0, -3), hovering=True)
    assert _arm(rig, on=False) == M.MAV_RESULT_DENIED and rig.cmd.armed
    assert _arm(rig, on=False, force=True) == M.MAV_RESULT_ACCEPTED and not rig.cmd.armed


def test_unknown_mode_and_non_custom_set_mode_are_unsupported() -> None:
    rig = Rig()
    assert rig.cmd.cmd_set_mode((float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), 9, 9, 0, 0, 0, 0),
                                rig.clock()) == M.MAV_RESULT_UNSUPPORTED
    assert rig.cmd.cmd_set_mode((0.0, 4, 3, 0, 0, 0, 0), rig.clock()) == M.MAV_RESULT_UNSUPPORTED
    with pytest.raises(ValueError, match="mode: must be one of"):
        rig.cmd.set_mode("SPORT", "test", rig.clock())


def test_rejected_setpoints_do_not_refresh_the_stream() -> None:
    rig = Rig()
    assert not rig.setpoint(frame=M.MAV_FRAME_GLOBAL)
    assert not rig.setpoint(frame=M.MAV_FRAME_LOCAL_OFFSET_NED)  # PX4: LOCAL_NED, BODY_NED only
    accel_mask = 0b0000_1100_0011_1111  # acceleration only, yaw and yaw rate ignored
    assert not rig.setpoint(mask=accel_mask | 512)  # FORCE_SET with an acceleration
    assert not rig.setpoint(mask=0b0000_1101_1111_1111)  # no position, velocity or acceleration
    assert [t for _t, t in rig.said.texts] == [
        "SET_POSITION_TARGET_LOCAL_NED coordinate frame 0 unsupported",
        "SET_POSITION_TARGET_LOCAL_NED coordinate frame 7 unsupported",
        "SET_POSITION_TARGET_LOCAL_NED force not supported",
        "SET_POSITION_TARGET_LOCAL_NED invalid"]
    assert not rig.cmd.setpoint_times
    assert rig.setpoint(mask=VELOCITY_MASK | 512)  # FORCE_SET without acceleration: accepted
    assert len(rig.cmd.setpoint_times) == 1


@pytest.mark.parametrize(("action", "first"), [(0, "HOLD"), (3, "RTL"), (4, "LAND"), (5, "HOLD")])
def test_offboard_loss_acts_after_com_of_loss_t(action: int, first: str) -> None:
    rig = Rig(pos_m=(0, 0, -3), hovering=True, COM_OBL_RC_ACT=action)
    rig.setpoint()
    t_last_s = rig.clock()
    rig.cmd.request_mode("OFFBOARD", "test", rig.clock())
    rig.run(0.5)
    assert rig.cmd.mode == "OFFBOARD"  # 0.5 s is not older than COM_OF_LOSS_T
    rig.run(0.02)
    assert rig.cmd.mode == first
    (failsafe,) = [e for e in rig.truth.events if e["kind"] == "failsafe"]
    assert failsafe["t_s"] == t_last_s + 0.5 + DT_S  # the first tick that is older
    assert rig.said.texts[-1][1] == "Failsafe: offboard signal lost"
    rig.run(NO_RC_FALLBACK_DELAY_S + 0.02)
    if action == 0:  # no RC for the Position fallback: hold, then return
        assert rig.modes()[-1] == ("RTL", "failsafe: offboard loss, no RC fallback")
        assert rig.truth.mode_changes[-1]["t_s"] == failsafe["t_s"] + NO_RC_FALLBACK_DELAY_S
    else:
        assert rig.cmd.mode == first


def test_offboard_loss_with_disarm_action_disarms_and_holds() -> None:
    rig = Rig(pos_m=(0, 0, -3), hovering=True, COM_OBL_RC_ACT=7)
    rig.setpoint()
    rig.cmd.request_mode("OFFBOARD", "test", rig.clock())
    rig.run(0.6)
    assert not rig.cmd.armed and rig.cmd.mode == "HOLD"


def test_a_steady_stream_keeps_offboard() -> None:
    rig = Rig(pos_m=(0, 0, -3), hovering=True)
    rig.setpoint()
    rig.cmd.request_mode("OFFBOARD", "test", rig.clock())
    rig.run(3.0, stream=True)
    assert rig.cmd.mode == "OFFBOARD" and not [e for e in rig.truth.events
                                                if e["kind"] == "failsafe"]


def test_auto_disarm_without_takeoff_after_spoolup_and_com_disarm_prflt() -> None:
    rig = Rig(COM_SPOOLUP_TIME=1.0)
    t_arm_s = rig.clock()
    _arm(rig)
    rig.run(10.99)  # PX4's handleAutoDisarm: COM_SPOOLUP_TIME + COM_DISARM_PRFLT
    assert rig.cmd.armed
    rig.run(0.03)
    assert not rig.cmd.armed
    (ev,) = [e for e in rig.truth.events if e["kind"] == "disarmed"]
    assert ev["text"] == "auto disarm: no takeoff" and ev["t_s"] - t_arm_s >= 11.0


def test_takeoff_climbs_to_mis_takeoff_alt_then_holds_and_lands_and_disarms() -> None:
    rig = Rig()
    assert rig.cmd.cmd_takeoff((0, 0, 0, 0, 0, 0, math.nan), rig.clock()) \
        == M.MAV_RESULT_TEMPORARILY_REJECTED
    _arm(rig)
    assert rig.cmd.cmd_takeoff((0, 0, 0, 0, 0, 0, math.nan), rig.clock()) == M.MAV_RESULT_ACCEPTED
    rig.run(12.0)
    assert rig.modes() == [("TAKEOFF", "command"), ("HOLD", "takeoff complete")]
    assert rig.flight.position_m[2] == pytest.approx(-2.5, abs=0.15) and not rig.cmd.landed
    rig.cmd.cmd_land((), rig.clock())
    for _ in range(round(10.0 / DT_S)):
        rig.run(DT_S)
        if rig.flight.landed:
            break
    assert rig.flight.landed and rig.cmd.armed and not rig.cmd.landed
    (touchdown,) = [e for e in rig.truth.events if e["kind"] == "touchdown"]
    rig.run(4.0)
    assert not rig.cmd.armed
    landed, disarm = [e for e in rig.truth.events if e["kind"] in ("landed", "disarmed")][-2:]
    assert disarm["text"] == "auto disarm after landing"
    # PX4's land detector: three stages of 1/3 s after the touchdown, then COM_DISARM_LAND.
    assert 1.0 <= landed["t_s"] - touchdown["t_s"] <= 1.0 + 2 * DT_S
    assert 2.0 <= disarm["t_s"] - landed["t_s"] <= 2.0 + DT_S


def test_takeoff_altitude_from_param7_amsl() -> None:
    rig = Rig()
    _arm(rig)
    rig.cmd.cmd_takeoff((0, 0, 0, 0, 0, 0, 488.0 + 4.0), rig.clock())
    assert rig.cmd.takeoff_target_m[2] == pytest.approx(-4.0)


def test_geofence_acts_once_on_the_breach_edge() -> None:
    rig = Rig(pos_m=(4.0, 0, -3), hovering=True, GF_MAX_HOR_DIST=5.0, GF_ACTION=2)
    rig.setpoint(vx=2.0)
    rig.cmd.request_mode("OFFBOARD", "test", rig.clock())
    events: list[dict[str, Any]] = []
    for _ in range(300):
        rig.run(DT_S)
        rig.setpoint(vx=2.0)
        events = [e for e in rig.truth.events if e["kind"] == "geofence"]
        if events:
            break
    assert len(events) == 1 and rig.cmd.mode == "HOLD"
    assert rig.said.texts[-1][1] == "Geofence exceeded"
    assert math.hypot(*rig.flight.position_m[:2]) > 5.0


def test_geofence_terminate_disarms() -> None:
    rig = Rig(pos_m=(0, 0, -6), hovering=True, GF_MAX_VER_DIST=5.0, GF_ACTION=4)
    rig.run(DT_S)
    assert not rig.cmd.armed
    assert rig.truth.events[-1]["text"] == "failsafe: geofence terminate"

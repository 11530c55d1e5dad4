"""The mock's commander: vehicle commands, flight modes, arming and the failsafes, as PX4's
commander and offboard mode do them (shared/notes/MAVSDK4_AND_PX4_FACTS.md is the reference;
docs/sitl.md lists the PX4 source file behind each rule).

Every method that depends on time takes ``now_s`` (the mock's clock), so the rules below are
testable without sockets or threads.

- Modes are PX4's (main, sub) pairs (``PX4_MODES``), including the manual ones an operator can
  take over to. A mode or arm change is seen on the ground only with the next 1 Hz heartbeat,
  as on PX4 (the commander announces nothing itself).
- The manual modes (``MANUAL_MODES``) need manual control: over MAVLink they are refused, as
  PX4 refuses them without RC; the control port's ``set_mode`` is an operator with RC.
- Offboard needs a fresh setpoint stream (>2 Hz: the latest setpoint younger than
  ``SETPOINT_STREAM_S``), both to switch to OFFBOARD and to arm while OFFBOARD is selected;
  one fresh setpoint is enough, which is why MAVSDK's ``set_*()`` then ``start()`` works.
- In OFFBOARD a setpoint older than COM_OF_LOSS_T triggers COM_OBL_RC_ACT and a STATUSTEXT.
  Without RC, PX4 cannot fall back to Position/Altitude/Stabilized: those choices hold, then
  return after ``NO_RC_FALLBACK_DELAY_S`` (docs/sitl.md: what real SIH does).
- Landed is the land detector's (``sitl.land_detector``), not the touchdown: disarming in the
  air is denied unless forced (``FORCE_DISARM_MAGIC``); auto-disarm COM_DISARM_LAND after
  landed, or COM_SPOOLUP_TIME + COM_DISARM_PRFLT after arming without a take-off.
- Take-off: spool-up and the take-off ramp (``sitl.land_detector.TakeoffHandling``) limit the
  climb of any mode, offboard included.
- Home is set again at arming and at take-off (COM_HOME_EN), as PX4's commander does; RTL and
  the geofence are relative to it.
- Geofence: GF_MAX_HOR_DIST / GF_MAX_VER_DIST (0 = off), GF_ACTION on the breach's edge.
- SET_POSITION_TARGET_LOCAL_NED: PX4's type_mask, frame and NaN rules (``sitl.setpoint``).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sitl import land_detector as ld
from sitl.flight_model import FlightModel, ParamLookup
from sitl.ground_truth import GroundTruth
from sitl.setpoint import Setpoint, parse_setpoint, setpoint_to_fly, setpoint_valid

log = logging.getLogger(__name__)

M = mavlink

#: PX4 (main mode, sub mode) for the modes the mock knows (px4_custom_mode.h).
PX4_MODES: dict[str, tuple[int, int]] = {
    "MANUAL": (1, 0),
    "ALTCTL": (2, 0),
    "POSCTL": (3, 0),
    "TAKEOFF": (4, 2),
    "HOLD": (4, 3),
    "RTL": (4, 5),
    "LAND": (4, 6),
    "ACRO": (5, 0),
    "OFFBOARD": (6, 0),
    "STABILIZED": (7, 0),
}
MODE_BY_PX4 = {v: k for k, v in PX4_MODES.items()}
#: Modes that need manual control (PX4's mode_requirements.cpp): refused over MAVLink, no RC.
MANUAL_MODES = frozenset({"MANUAL", "ALTCTL", "POSCTL", "ACRO", "STABILIZED"})
_MODE_TEXT = {"MANUAL": "Manual", "ALTCTL": "Altitude", "POSCTL": "Position", "ACRO": "Acro",
              "STABILIZED": "Stabilized"}

FORCE_DISARM_MAGIC = 21196  # param2 of ARM_DISARM that forces a disarm in the air
NO_RC_FALLBACK_DELAY_S = 1.0
SETPOINT_STREAM_S = 0.5  # >2 Hz: the latest setpoint must be younger than this
HOLD_LOOKAHEAD_S = 0.4  # Hold brakes to a point ahead of the vehicle instead of snapping back
TAKEOFF_DONE_M = 0.1

# COM_OBL_RC_ACT -> the mode offboard loss switches to (6 terminate, 7 disarm: none)
_OFFBOARD_LOSS_MODE = {0: "HOLD", 1: "HOLD", 2: "HOLD", 3: "RTL", 4: "LAND", 5: "HOLD"}
_RC_FALLBACK_ACTIONS = (0, 1, 2)  # Position, Altitude, Stabilized: need RC, which we lack
_GEOFENCE_MODE = {2: "HOLD", 3: "RTL", 5: "LAND"}  # GF_ACTION; 4 terminates, 1 only warns
_GF_TERMINATE = 4


class Announcer(Protocol):
    """What the commander tells the ground (the telemetry side implements it)."""

    def statustext(self, severity: int, text: str, now_s: float) -> None: ...


class Commander:
    """Modes, arming and failsafes over one ``FlightModel``."""

    def __init__(self, flight: FlightModel, param: ParamLookup, truth: GroundTruth,
                 announce: Announcer, home_alt_m: float) -> None:
        self.flight = flight
        self.param = param
        self.truth = truth
        self.announce = announce
        self.home_alt_m = home_alt_m
        self.ground = ld.Ground(flight, param)
        self.reset(0.0)

    def reset(self, now_s: float, hovering: bool = False) -> None:
        """Hold, disarmed, no setpoint (after ``flight.reset``); ``hovering=True`` and in the
        air: armed in Hold instead, as if it had taken off (fast tests)."""
        pos = self.flight.position_m
        self.mode = "HOLD"
        self.hold_target_m = pos.copy()
        self.takeoff_target_m = pos.copy()
        self.home_m = np.zeros(3) if pos[2] < 0.0 else pos.copy()
        self.setpoint: Setpoint | None = None
        self.last_valid: Setpoint | None = None
        self.flown: Setpoint | None = None  # what the position controller flies in OFFBOARD
        self.setpoint_times: deque[float] = deque(maxlen=2)
        self.t_armed_s = -math.inf
        self.t_landed_s = now_s
        self.took_off_since_arm = False
        self.fence_breached = False
        self.failsafe_latched = False
        self.fallback_rtl_at_s: float | None = None
        flying = hovering and not self.flight.landed
        self.ground.reset(flying)
        if flying:
            self.flight.armed = True
            self.t_armed_s = now_s
            self.took_off_since_arm = True

    @property
    def armed(self) -> bool:
        return self.flight.armed

    @property
    def landed(self) -> bool:
        """The land detector's landed state (what PX4 reports and acts on)."""
        return self.ground.land.landed

    # --- modes and arming -----------------------------------------------------------------
    def set_mode(self, name: str, reason: str, now_s: float) -> None:
        if name not in PX4_MODES:
            raise ValueError(f"mode: must be one of {sorted(PX4_MODES)}, got {name!r}")
        old = self.mode
        f = self.flight
        if name in ("HOLD", "POSCTL"):
            self.hold_target_m = f.position_m + f.velocity_m_s * HOLD_LOOKAHEAD_S
            if f.landed:
                self.hold_target_m = f.position_m
        if name in ("LAND", "ALTCTL"):
            self.hold_target_m = f.position_m
        f.yaw_target_rad = f.yaw_rad
        self.failsafe_latched = False
        self.fallback_rtl_at_s = None
        self.mode = name
        if old != name:
            log.info("mode %s -> %s (%s)", old, name, reason)
            self.truth.mode_change(now_s, old, name, reason)

    def set_armed(self, armed: bool, reason: str, now_s: float) -> None:
        if armed == self.armed:
            return
        self.flight.set_armed(armed)
        log.info("%s (%s)", "armed" if armed else "disarmed", reason)
        self.truth.event(now_s, "armed" if armed else "disarmed", reason)
        if armed:
            self.t_armed_s = now_s
            self.took_off_since_arm = False
            self._set_home("arming", now_s)

    def _set_home(self, why: str, now_s: float) -> None:
        """Commander's HomePosition::setHomePosition, at arming and at take-off."""
        if self.param("COM_HOME_EN", 1) >= 0.5:
            self.home_m = self.flight.position_m
            self.truth.event(now_s, "home", f"{why}: {np.round(self.home_m, 2).tolist()}")

    def setpoints_fresh(self, now_s: float) -> bool:
        ts = self.setpoint_times
        return bool(ts) and now_s - ts[-1] <= SETPOINT_STREAM_S

    def request_mode(self, name: str, reason: str, now_s: float) -> int:
        """A mode change asked for over MAVLink; the MAV_RESULT."""
        if name == "OFFBOARD" and not self.setpoints_fresh(now_s):
            self.announce.statustext(M.MAV_SEVERITY_CRITICAL,
                                     "Switching to Offboard is currently not possible", now_s)
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        if name in MANUAL_MODES:  # no manual control input: PX4 refuses these modes
            self.announce.statustext(
                M.MAV_SEVERITY_CRITICAL,
                f"Switching to {_MODE_TEXT[name]} is currently not possible", now_s)
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        if name == "TAKEOFF":
            if not self.armed:
                return M.MAV_RESULT_TEMPORARILY_REJECTED
            self._set_takeoff_target(self.param("MIS_TAKEOFF_ALT", 2.5))
        self.set_mode(name, reason, now_s)
        return M.MAV_RESULT_ACCEPTED

    def _set_takeoff_target(self, alt_m: float) -> None:
        pos = self.flight.position_m
        self.takeoff_target_m = np.array([pos[0], pos[1], min(self.home_m[2] - alt_m, pos[2])])

    def on_setpoint(self, msg: Any, t_rx: float) -> bool:
        """An offboard setpoint read at ``t_rx``; False if PX4's rules reject it."""
        sp, why = parse_setpoint(msg, t_rx, self.flight.yaw_rad)
        if sp is None:
            self.announce.statustext(M.MAV_SEVERITY_CRITICAL, why, t_rx)
            return False
        self.setpoint = sp
        if setpoint_valid(sp):
            self.last_valid = sp
        self.setpoint_times.append(t_rx)
        return True

    # --- commands (COMMAND_LONG / COMMAND_INT params p1..p7 as p[0..6]) -------------------
    def commands(self) -> dict[int, Callable[[tuple, float], int]]:
        return {
            M.MAV_CMD_COMPONENT_ARM_DISARM: self.cmd_arm_disarm,
            M.MAV_CMD_NAV_TAKEOFF: self.cmd_takeoff,
            M.MAV_CMD_NAV_LAND: self.cmd_land,
            M.MAV_CMD_NAV_RETURN_TO_LAUNCH: self.cmd_rtl,
            M.MAV_CMD_DO_SET_MODE: self.cmd_set_mode,
        }

    def cmd_arm_disarm(self, p: tuple, now_s: float) -> int:
        if p[0] >= 0.5:
            if self.armed:
                return M.MAV_RESULT_ACCEPTED
            if self.mode == "OFFBOARD" and not self.setpoints_fresh(now_s):
                self.announce.statustext(M.MAV_SEVERITY_CRITICAL,
                                         "Arming denied: offboard signal lost", now_s)
                return M.MAV_RESULT_DENIED
            self.set_armed(True, "command", now_s)
            return M.MAV_RESULT_ACCEPTED
        if not self.armed:
            return M.MAV_RESULT_ACCEPTED
        if not self.landed and round(p[1]) != FORCE_DISARM_MAGIC:
            self.announce.statustext(M.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed",
                                     now_s)
            return M.MAV_RESULT_DENIED
        self.set_armed(False, "command", now_s)
        return M.MAV_RESULT_ACCEPTED

    def cmd_takeoff(self, p: tuple, now_s: float) -> int:
        if not self.armed:
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        alt = self.param("MIS_TAKEOFF_ALT", 2.5)
        home_amsl_m = self.home_alt_m - self.home_m[2]
        if math.isfinite(p[6]) and p[6] - home_amsl_m > 0.5:
            alt = p[6] - home_amsl_m  # param7 is AMSL
        self._set_takeoff_target(alt)
        self.set_mode("TAKEOFF", "command", now_s)
        return M.MAV_RESULT_ACCEPTED

    def cmd_land(self, _p: tuple, now_s: float) -> int:
        self.set_mode("LAND", "command", now_s)
        return M.MAV_RESULT_ACCEPTED

    def cmd_rtl(self, _p: tuple, now_s: float) -> int:
        self.set_mode("RTL", "command", now_s)
        return M.MAV_RESULT_ACCEPTED

    def cmd_set_mode(self, p: tuple, now_s: float) -> int:
        if not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return M.MAV_RESULT_UNSUPPORTED
        name = MODE_BY_PX4.get((int(p[1]), int(p[2])))
        if name is None:
            return M.MAV_RESULT_UNSUPPORTED
        return self.request_mode(name, "command", now_s)

    # --- one tick -------------------------------------------------------------------------
    def step(self, t_s: float) -> None:
        """The failsafes at ``t_s``, then the mode's command through the take-off handling
        and one physics step, then the land detector."""
        self.failsafes(t_s)
        f = self.flight
        cmd = yaw_rate = None
        offboard = False
        if f.armed:
            cmd = self.ground.limit(self._mode_command(t_s), self.mode, self.setpoint, t_s)
            # PX4 feeds an offboard yaw rate forward with or without a yaw (sitl.flight_model)
            sp = self.flown
            offboard = self.mode == "OFFBOARD" and sp is not None
            if offboard and not math.isnan(sp.yaw_rate_rad_s):
                yaw_rate = sp.yaw_rate_rad_s
        else:
            self.ground.disarmed(t_s)  # the next arm spools up again
        _lifted_off, touched_down = f.step(cmd, yaw_rate, offboard)
        if touched_down:
            self.truth.event(t_s, "touchdown", f"at {np.round(f.position_m, 2).tolist()}")
        self._detect_land(t_s, cmd)

    def _detect_land(self, t_s: float, cmd: np.ndarray | None) -> None:
        change = self.ground.update(t_s, cmd)
        if change == "takeoff":
            self.took_off_since_arm = True
            self.truth.event(t_s, "takeoff detected", "land detector")
            self._set_home("take-off", t_s)
        elif change == "landed":
            self.t_landed_s = t_s
            self.truth.event(t_s, "landed", "land detector")

    def _mode_command(self, t_s: float) -> np.ndarray:
        """The velocity command (NED) the current mode asks of the velocity controller."""
        f, m = self.flight, self.mode
        if m == "OFFBOARD":
            self.flown = setpoint_to_fly(self.setpoint, self.last_valid, t_s)
            return f.offboard_command(self.flown)
        if m == "TAKEOFF":
            cmd = f.takeoff_command(self.takeoff_target_m)
            if abs(f.position_m[2] - self.takeoff_target_m[2]) < TAKEOFF_DONE_M:
                self.set_mode("HOLD", "takeoff complete", t_s)
                self.hold_target_m = self.takeoff_target_m.copy()
            return cmd
        if m == "LAND":
            return f.land_command(self.hold_target_m)
        if m == "RTL":
            return f.rtl_command(self.home_m)
        if m == "ALTCTL":
            return f.coast_command(self.hold_target_m[2])
        if m in ("MANUAL", "STABILIZED", "ACRO"):
            return f.coast_command(None)
        return f.hold_command(self.hold_target_m)

    # --- failsafes ------------------------------------------------------------------------
    def failsafes(self, now_s: float) -> None:
        if self.mode == "OFFBOARD" and not self.failsafe_latched:
            sp_t = self.setpoint_times[-1] if self.setpoint_times else -math.inf
            if now_s - sp_t > self.param("COM_OF_LOSS_T", 1.0):
                self._offboard_loss(now_s)
        if self.armed:
            self._auto_disarm(now_s)
        if self.fallback_rtl_at_s is not None and now_s >= self.fallback_rtl_at_s:
            self.set_mode("RTL", "failsafe: offboard loss, no RC fallback", now_s)
        if self.armed and not self.flight.landed:
            self._geofence(now_s)

    def _auto_disarm(self, now_s: float) -> None:
        """Commander::handleAutoDisarm: landed for COM_DISARM_LAND after a take-off, or
        COM_SPOOLUP_TIME + COM_DISARM_PRFLT after arming without one."""
        if self.took_off_since_arm:
            limit = self.param("COM_DISARM_LAND", 2.0)
            if limit > 0 and self.landed and now_s - self.t_landed_s >= limit:
                self.set_armed(False, "auto disarm after landing", now_s)
        else:
            limit = self.param("COM_DISARM_PRFLT", 10.0)
            if limit > 0 and now_s - self.t_armed_s >= limit + self.param("COM_SPOOLUP_TIME", 1.0):
                self.set_armed(False, "auto disarm: no takeoff", now_s)

    def _offboard_loss(self, now_s: float) -> None:
        action = int(self.param("COM_OBL_RC_ACT", 0))
        mode = _OFFBOARD_LOSS_MODE.get(action)
        self.announce.statustext(M.MAV_SEVERITY_CRITICAL, "Failsafe: offboard signal lost", now_s)
        self.truth.event(now_s, "failsafe", f"offboard loss, COM_OBL_RC_ACT={action}")
        if mode is not None:
            self.set_mode(mode, "failsafe: offboard loss", now_s)
            if action in _RC_FALLBACK_ACTIONS:  # no RC: hold, and then return
                self.fallback_rtl_at_s = now_s + NO_RC_FALLBACK_DELAY_S
        else:  # 6 terminate, 7 disarm
            self.set_armed(False, "failsafe: offboard loss", now_s)
            self.set_mode("HOLD", "failsafe: offboard loss", now_s)
        self.failsafe_latched = True

    def _geofence(self, now_s: float) -> None:
        pos = self.flight.position_m - self.home_m  # PX4's geofence distances are from home
        hor_max = self.param("GF_MAX_HOR_DIST", 0.0)
        ver_max = self.param("GF_MAX_VER_DIST", 0.0)
        breach = (hor_max > 0 and math.hypot(pos[0], pos[1]) > hor_max) or \
            (ver_max > 0 and -pos[2] > ver_max)
        if breach and not self.fence_breached:
            action = int(self.param("GF_ACTION", 0))
            self.truth.event(now_s, "geofence", f"breach at {np.round(pos, 2).tolist()}")
            if action >= 1:
                self.announce.statustext(M.MAV_SEVERITY_CRITICAL, "Geofence exceeded", now_s)
            mode = _GEOFENCE_MODE.get(action)
            if mode is not None:
                self.set_mode(mode, "failsafe: geofence", now_s)
            elif action == _GF_TERMINATE:
                self.set_armed(False, "failsafe: geofence terminate", now_s)
        self.fence_breached = breach

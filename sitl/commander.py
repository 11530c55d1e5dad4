"""The mock's commander: vehicle commands, flight modes, arming and the failsafes, as PX4's
commander and offboard mode do them (shared/notes/MAVSDK4_AND_PX4_FACTS.md is the reference).

Every method that depends on time takes ``now_s`` (the mock's clock), so the rules below are
testable without sockets or threads.

- Modes are PX4's (main, sub) pairs (``PX4_MODES``); every arm or mode change announces an
  extra heartbeat (it cuts MAVSDK's view lag).
- Offboard needs a fresh setpoint stream (>2 Hz: the latest setpoint younger than
  ``SETPOINT_STREAM_S``), both to switch to OFFBOARD and to arm while OFFBOARD is selected;
  one fresh setpoint is enough, which is why MAVSDK's ``set_*()`` then ``start()`` works.
- In OFFBOARD a setpoint older than COM_OF_LOSS_T triggers COM_OBL_RC_ACT and a STATUSTEXT.
  Without RC, PX4 cannot fall back to Position/Altitude/Stabilized: those choices hold, then
  return after ``NO_RC_FALLBACK_DELAY_S`` (docs/sitl.md: what real SIH does).
- Auto-disarm: COM_DISARM_LAND after a touchdown, COM_DISARM_PRFLT when armed and never
  lifted off. Disarming in the air is denied unless forced (``FORCE_DISARM_MAGIC``).
- Geofence: GF_MAX_HOR_DIST / GF_MAX_VER_DIST (0 = off), GF_ACTION on the breach's edge.
- SET_POSITION_TARGET_LOCAL_NED: PX4's type_mask and frame rules (``parse_setpoint``).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sitl.flight_model import FlightModel, ParamLookup, Setpoint
from sitl.ground_truth import GroundTruth

log = logging.getLogger(__name__)

M = mavlink

#: PX4 (main mode, sub mode) for the modes the mock knows.
PX4_MODES: dict[str, tuple[int, int]] = {
    "POSCTL": (3, 0),
    "OFFBOARD": (6, 0),
    "TAKEOFF": (4, 2),
    "HOLD": (4, 3),
    "RTL": (4, 5),
    "LAND": (4, 6),
}
MODE_BY_PX4 = {v: k for k, v in PX4_MODES.items()}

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

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (POSITION_TARGET_TYPEMASK)
_IGNORE_POS = (1, 2, 4)
_IGNORE_VEL = (8, 16, 32)
_IGNORE_YAW = 1024
_IGNORE_YAW_RATE = 2048
_FORCE_SET = 512
_OFFBOARD_FRAMES = (
    M.MAV_FRAME_LOCAL_NED,
    M.MAV_FRAME_LOCAL_OFFSET_NED,
    M.MAV_FRAME_BODY_NED,
    M.MAV_FRAME_BODY_OFFSET_NED,
)


class Announcer(Protocol):
    """What the commander tells the ground (the telemetry side implements it)."""

    def heartbeat_now(self, now_s: float) -> None: ...

    def statustext(self, severity: int, text: str, now_s: float) -> None: ...


def parse_setpoint(msg: Any, t_rx: float, yaw_rad: float,
                   position_m: np.ndarray) -> Setpoint | None:
    """PX4's rules: a known local frame; per axis a component counts if its ignore bit is
    clear and its value finite (NaN means "not set"); body frames rotate by the current
    yaw, offset frames are relative to the current position. None: rejected."""
    mask, frame = msg.type_mask, msg.coordinate_frame
    if frame not in _OFFBOARD_FRAMES or mask & _FORCE_SET:
        return None
    raw_p = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
    raw_v = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
    pos = np.array([raw_p[i] if not mask & b else np.nan for i, b in enumerate(_IGNORE_POS)])
    vel = np.array([raw_v[i] if not mask & b else np.nan for i, b in enumerate(_IGNORE_VEL)])
    if frame in (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED):
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        pos = rot @ np.nan_to_num(pos, nan=0.0) + np.where(np.isnan(pos), np.nan, 0.0)
        if np.any(np.isnan(vel)) and not np.all(np.isnan(vel[:2])):
            vel = np.where(np.isnan(vel), 0.0, vel)  # a body velocity needs both xy axes
        vel = rot @ vel
    if frame != M.MAV_FRAME_LOCAL_NED:
        pos = pos + position_m
    yaw = msg.yaw if not mask & _IGNORE_YAW and math.isfinite(msg.yaw) else math.nan
    yaw_rate = (msg.yaw_rate if not mask & _IGNORE_YAW_RATE and math.isfinite(msg.yaw_rate)
                else math.nan)
    return Setpoint(t_rx, pos, vel, float(yaw), float(yaw_rate))


class Commander:
    """Modes, arming and failsafes over one ``FlightModel``."""

    def __init__(self, flight: FlightModel, param: ParamLookup, truth: GroundTruth,
                 announce: Announcer, home_alt_m: float) -> None:
        self.flight = flight
        self.param = param
        self.truth = truth
        self.announce = announce
        self.home_alt_m = home_alt_m
        self.reset(0.0)

    def reset(self, now_s: float, hovering: bool = False) -> None:
        """Hold, disarmed, no setpoint (after ``flight.reset``); ``hovering=True`` and in the
        air: armed in Hold instead, as if it had taken off (fast tests)."""
        pos = self.flight.position_m
        self.mode = "HOLD"
        self.hold_target_m = pos.copy()
        self.takeoff_target_m = pos.copy()
        self.setpoint: Setpoint | None = None
        self.setpoint_times: deque[float] = deque(maxlen=2)
        self.t_armed_s = -math.inf
        self.t_landed_s = now_s
        self.took_off_since_arm = False
        self.fence_breached = False
        self.failsafe_latched = False
        self.fallback_rtl_at_s: float | None = None
        if hovering and not self.flight.landed:
            self.flight.armed = True
            self.t_armed_s = now_s
            self.took_off_since_arm = True

    @property
    def armed(self) -> bool:
        return self.flight.armed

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
        if name == "LAND":
            self.hold_target_m = f.position_m
        f.yaw_target_rad = f.yaw_rad
        self.failsafe_latched = False
        self.fallback_rtl_at_s = None
        self.mode = name
        if old != name:
            log.info("mode %s -> %s (%s)", old, name, reason)
            self.truth.mode_change(now_s, old, name, reason)
        self.announce.heartbeat_now(now_s)

    def set_armed(self, armed: bool, reason: str, now_s: float) -> None:
        if armed == self.armed:
            return
        self.flight.set_armed(armed)
        if armed:
            self.t_armed_s = now_s
            self.took_off_since_arm = False
        log.info("%s (%s)", "armed" if armed else "disarmed", reason)
        self.truth.event(now_s, "armed" if armed else "disarmed", reason)
        self.announce.heartbeat_now(now_s)

    def setpoints_fresh(self, now_s: float) -> bool:
        ts = self.setpoint_times
        return bool(ts) and now_s - ts[-1] <= SETPOINT_STREAM_S

    def request_mode(self, name: str, reason: str, now_s: float) -> int:
        """A mode change asked for over MAVLink; the MAV_RESULT."""
        if name == "OFFBOARD" and not self.setpoints_fresh(now_s):
            self.announce.statustext(M.MAV_SEVERITY_CRITICAL,
                                     "Switching to Offboard is currently not possible", now_s)
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        if name == "TAKEOFF":
            if not self.armed:
                return M.MAV_RESULT_TEMPORARILY_REJECTED
            self._set_takeoff_target(self.param("MIS_TAKEOFF_ALT", 2.5))
        self.set_mode(name, reason, now_s)
        return M.MAV_RESULT_ACCEPTED

    def _set_takeoff_target(self, alt_m: float) -> None:
        pos = self.flight.position_m
        self.takeoff_target_m = np.array([pos[0], pos[1], min(-alt_m, pos[2])])

    def on_setpoint(self, msg: Any, t_rx: float) -> bool:
        """An offboard setpoint read at ``t_rx``; False if PX4's rules reject it."""
        sp = parse_setpoint(msg, t_rx, self.flight.yaw_rad, self.flight.position_m)
        if sp is None:
            return False
        self.setpoint = sp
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
        if not self.flight.landed and round(p[1]) != FORCE_DISARM_MAGIC:
            self.announce.statustext(M.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed",
                                     now_s)
            return M.MAV_RESULT_DENIED
        self.set_armed(False, "command", now_s)
        return M.MAV_RESULT_ACCEPTED

    def cmd_takeoff(self, p: tuple, now_s: float) -> int:
        if not self.armed:
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        alt = self.param("MIS_TAKEOFF_ALT", 2.5)
        if math.isfinite(p[6]) and p[6] - self.home_alt_m > 0.5:
            alt = p[6] - self.home_alt_m  # param7 is AMSL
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
        """The failsafes at ``t_s``, then the mode's command through one physics step."""
        self.failsafes(t_s)
        f = self.flight
        cmd = yaw_rate = None
        if f.armed:
            cmd = self._mode_command(t_s)
            sp = self.setpoint
            if self.mode == "OFFBOARD" and sp is not None and math.isnan(sp.yaw_rad) \
                    and not math.isnan(sp.yaw_rate_rad_s):
                yaw_rate = sp.yaw_rate_rad_s
        lifted_off, touched_down = f.step(cmd, yaw_rate)
        if lifted_off:
            self.took_off_since_arm = True
        if touched_down:
            self.t_landed_s = t_s
            self.truth.event(t_s, "touchdown", f"at {np.round(f.position_m, 2).tolist()}")

    def _mode_command(self, t_s: float) -> np.ndarray:
        """The velocity command (NED) the current mode asks of the velocity controller."""
        f, m = self.flight, self.mode
        if m == "OFFBOARD":
            return f.offboard_command(self.setpoint)
        if m == "TAKEOFF":
            cmd = f.takeoff_command(self.takeoff_target_m)
            if abs(f.position_m[2] - self.takeoff_target_m[2]) < TAKEOFF_DONE_M:
                self.set_mode("HOLD", "takeoff complete", t_s)
                self.hold_target_m = self.takeoff_target_m.copy()
            return cmd
        if m == "LAND":
            return f.land_command(self.hold_target_m)
        if m == "RTL":
            return f.rtl_command()
        return f.hold_command(self.hold_target_m)

    # --- failsafes ------------------------------------------------------------------------
    def failsafes(self, now_s: float) -> None:
        if self.mode == "OFFBOARD" and not self.failsafe_latched:
            sp_t = self.setpoint_times[-1] if self.setpoint_times else -math.inf
            if now_s - sp_t > self.param("COM_OF_LOSS_T", 1.0):
                self._offboard_loss(now_s)
        if self.armed and self.flight.landed:
            self._auto_disarm(now_s)
        if self.fallback_rtl_at_s is not None and now_s >= self.fallback_rtl_at_s:
            self.set_mode("RTL", "failsafe: offboard loss, no RC fallback", now_s)
        if self.armed and not self.flight.landed:
            self._geofence(now_s)

    def _auto_disarm(self, now_s: float) -> None:
        if self.took_off_since_arm:
            limit = self.param("COM_DISARM_LAND", 2.0)
            if limit > 0 and now_s - self.t_landed_s > limit:
                self.set_armed(False, "auto disarm after landing", now_s)
        else:
            limit = self.param("COM_DISARM_PRFLT", 10.0)
            if limit > 0 and now_s - self.t_armed_s > limit:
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
        pos = self.flight.position_m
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

"""Offboard setpoints as PX4 reads and flies them.

Reading (PX4 ``src/modules/mavlink/mavlink_receiver.cpp``,
``handle_message_set_position_target_local_ned`` and ``fill_offboard_control_mode``):

- Frames: MAV_FRAME_LOCAL_NED and MAV_FRAME_BODY_NED only; any other frame is refused with a
  STATUSTEXT ("... coordinate frame N unsupported").
- LOCAL_NED: each component is NaN where its ignore bit is set, else the value as sent, so a
  NaN value with its bit clear is NaN too: "not set", exactly like an ignored one.
- BODY_NED: if any velocity ignore bit is set, the whole velocity is unset; otherwise it is
  rotated by the vehicle's yaw (a NaN in vx or vy makes both north and east NaN; vz is kept
  as sent). Position is always unset in the body frame.
- Yaw and yaw rate: NaN where ignored (or sent as NaN).
- FORCE_SET is refused only together with an acceleration.
- A setpoint with no position, velocity or acceleration component at all is refused with a
  STATUSTEXT ("SET_POSITION_TARGET_LOCAL_NED invalid"); any other one keeps the offboard
  signal alive.

Flying (PX4 ``src/modules/mc_pos_control/PositionControl/PositionControl.cpp`` ``_inputValid``
and ``MulticopterPositionControl.cpp``): every axis needs a finite position, velocity or
acceleration, and x and y come in pairs for each. An invalid setpoint is replaced by the last
valid one while that is younger than ``LAST_VALID_S`` (200 ms), then by the failsafe setpoint
"stop and wait" (zero velocity on all axes). So a NaN velocity component is not flown as zero at
once: the previous command continues for 200 ms first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

M = mavlink

LAST_VALID_S = 0.2  # MulticopterPositionControl: fall back on the last valid setpoint this long

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (POSITION_TARGET_TYPEMASK)
_IGNORE_POS = (1, 2, 4)
_IGNORE_VEL = (8, 16, 32)
_IGNORE_ACC = (64, 128, 256)
_FORCE_SET = 512
_IGNORE_YAW = 1024
_IGNORE_YAW_RATE = 2048
SUPPORTED_FRAMES = (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_NED)


@dataclass
class Setpoint:
    """One offboard setpoint in the local NED frame, NaN where not set."""

    t_s: float
    pos_m: np.ndarray
    vel_m_s: np.ndarray
    yaw_rad: float
    yaw_rate_rad_s: float
    #: only its validity is modelled: the mock flies no acceleration
    acc_m_s2: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))

    @classmethod
    def stop(cls, t_s: float) -> Setpoint:
        """PX4's failsafe setpoint with a valid velocity estimate: "stop and wait"."""
        nan3 = np.full(3, np.nan)
        return cls(t_s, nan3, np.zeros(3), math.nan, math.nan, nan3.copy())


def _masked(values: tuple[float, float, float], mask: int, bits: tuple[int, ...]) -> np.ndarray:
    return np.array([math.nan if mask & b else float(v) for v, b in zip(values, bits, strict=True)])


def _body_velocity(v: tuple[float, float, float], mask: int, yaw_rad: float) -> np.ndarray:
    """PX4 rotates vx, vy by the yaw alone and keeps vz (so a NaN spreads over north and
    east only); any ignored axis unsets all three."""
    if any(mask & b for b in _IGNORE_VEL):
        return np.full(3, np.nan)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], float(v[2])])


def _body_acceleration(a: tuple[float, float, float], mask: int, yaw_rad: float) -> np.ndarray:
    """PX4 multiplies by the attitude matrix: a NaN in any axis spoils all three."""
    if any(mask & b for b in _IGNORE_ACC):
        return np.full(3, np.nan)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return rot @ np.array(a, dtype=np.float64)


def parse_setpoint(msg: Any, t_rx: float, yaw_rad: float) -> tuple[Setpoint | None, str]:
    """PX4's reading of a SET_POSITION_TARGET_LOCAL_NED: (setpoint, "") or (None, why)."""
    mask, frame = msg.type_mask, msg.coordinate_frame
    pos_raw, vel_raw, acc_raw = (msg.x, msg.y, msg.z), (msg.vx, msg.vy, msg.vz), \
        (msg.afx, msg.afy, msg.afz)
    if frame == M.MAV_FRAME_LOCAL_NED:
        pos = _masked(pos_raw, mask, _IGNORE_POS)
        vel = _masked(vel_raw, mask, _IGNORE_VEL)
        acc = _masked(acc_raw, mask, _IGNORE_ACC)
    elif frame == M.MAV_FRAME_BODY_NED:
        pos = np.full(3, np.nan)
        vel = _body_velocity(vel_raw, mask, yaw_rad)
        acc = _body_acceleration(acc_raw, mask, yaw_rad)
    else:
        return None, f"SET_POSITION_TARGET_LOCAL_NED coordinate frame {frame} unsupported"
    yaw = math.nan if mask & _IGNORE_YAW else float(msg.yaw)
    yaw_rate = math.nan if mask & _IGNORE_YAW_RATE else float(msg.yaw_rate)
    has_acc = not np.all(np.isnan(acc))
    if has_acc and mask & _FORCE_SET:
        return None, "SET_POSITION_TARGET_LOCAL_NED force not supported"
    if np.all(np.isnan(pos)) and np.all(np.isnan(vel)) and not has_acc:
        return None, "SET_POSITION_TARGET_LOCAL_NED invalid"
    return Setpoint(t_rx, pos, vel, yaw, yaw_rate, acc), ""


def setpoint_valid(sp: Setpoint) -> bool:
    """PositionControl::_inputValid: every axis set, x and y in pairs."""
    p, v, a = np.isfinite(sp.pos_m), np.isfinite(sp.vel_m_s), np.isfinite(sp.acc_m_s2)
    if not np.all(p | v | a):
        return False
    return bool(p[0] == p[1] and v[0] == v[1] and a[0] == a[1])


def setpoint_to_fly(latest: Setpoint | None, last_valid: Setpoint | None,
                    now_s: float) -> Setpoint | None:
    """What the position controller flies: the latest if valid, else the last valid one for
    ``LAST_VALID_S``, else "stop and wait"."""
    if latest is None:
        return None
    if setpoint_valid(latest):
        return latest
    if last_valid is not None and now_s < last_valid.t_s + LAST_VALID_S:
        return last_valid
    return Setpoint.stop(now_s)

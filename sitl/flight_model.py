"""The mock's physics: ``sitl.world.VehicleBatch`` (the PX4-SIH-fitted velocity response,
limits from the parameters) for one vehicle, plus what the autopilot adds around it.

- Ground contact at z = 0 (NED: z < 0 is up), a landed state, and free fall under gravity
  when disarmed in the air.
- Yaw. In offboard, as PX4's attitude controller flies a trajectory setpoint's yaw (below);
  in the other modes a P loop on the yaw target limited by MPC_YAWRAUTO_MAX (the auto flight
  tasks' heading smoothing; their target is the yaw at the mode switch, so they never turn).
- Attitude: roll and pitch are the tilt that produces the horizontal acceleration, low-passed.
- Small P position loops for Hold / Takeoff / Land / RTL and for offboard position setpoints,
  and the operator's centred sticks in the manual modes (``coast_command``);
  velocity setpoints go straight into the velocity response (what PX4's offboard velocity
  control does). Acceleration-only setpoints are not modelled (zero velocity).
- The ``drift`` fault: the reported (estimated) position walks away from the truth.

Offboard yaw, as PX4 flies it (docs/sitl.md has the files). ``mavlink_receiver.cpp`` puts the
setpoint's yaw and yaw rate into the trajectory setpoint (NaN where ignored), and offboard sends it
straight to the position controller: no flight task, so MPC_YAWRAUTO_MAX does not apply (it limits
the auto tasks and goto setpoints only). ``PositionControl.cpp`` replaces a NaN yaw by the current
heading (no turn, no heading hold) and a NaN yaw rate by 0, and hands both to the attitude
controller as ``yaw_body`` and the feed-forward ``yaw_sp_move_rate``. ``AttitudeControl.cpp``: the
yaw error is scaled by MC_YAW_WEIGHT and the gain divided by it, so the yaw rate setpoint is
``(MC_YAW_P / w) 2 sin(w e / 2) + feed-forward`` (= MC_YAW_P e for small e), clamped to
MC_YAWRATE_MAX. The rate loop under it is not instantaneous: the yaw rate follows that rate
setpoint through a dead time and a first-order lag (``YAW_RATE_DEAD_TIME_S``,
``YAW_RATE_LAG_TAU_S``), fitted to PX4 SIH's ULogs (``vehicle_angular_velocity`` z against
``vehicle_rates_setpoint.yaw``). What makes PX4's rate loop slow (``mc_rate_control``: MC_YAWRATE_P
0.2, MC_YAWRATE_I 0.1, MC_YAWRATE_D 0, its yaw torque low-passed at MC_YAW_TQ_CUTOFF 2 Hz; SIH's
``sih.cpp``: yaw torque at most SIH_Q_MAX 0.1 N m on SIH_IZZ 0.03 kg m^2, the SIH_KDW 0.025
N m s angular damper, the motors' SIH_T_TAU 0.05 s) is not modelled term by term: the fit is
simpler (docs/sitl.md has it, its residual and where it was measured; no torque saturation).
The other modes' loop stays instantaneous (they only ever hold their heading).

Nothing here reads a clock: ``step`` advances by the fixed ``dt_s``.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

import numpy as np

from sitl.setpoint import Setpoint
from sitl.world import GRAVITY_M_S2, VehicleBatch, VehicleParams

__all__ = ["FlightModel", "ParamLookup", "Setpoint", "clamp_velocity", "wrap_pi"]

# Position-loop gains of the mock's own controllers (Hold, Takeoff, Land, RTL, position setpoints)
KP_XY_1_S = 1.0
KP_Z_1_S = 1.5
KP_YAW_1_S = 2.0  # the non-offboard modes' yaw loop (they only ever hold their heading)
TAKEOFF_CLIMB_CMD_M_S = -0.1  # an upward command stronger than this lifts the vehicle off
_TILT_TAU_S = 0.05  # the airframe's tilt lag
_RTL_AT_HOME_M = 0.3
_RTL_CLIMB_FIRST_M = 1.0  # farther from home than this, climb to the return altitude first
# PX4's yaw rate loop as SIH flies it (the module docstring): the yaw rate follows the attitude
# controller's rate setpoint this late, then through a first-order lag of this time constant.
YAW_RATE_DEAD_TIME_S = 0.12
YAW_RATE_LAG_TAU_S = 0.30

#: A parameter lookup: (name, default) -> value.
ParamLookup = Callable[[str, float], float]


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def clamp_velocity(v: np.ndarray, xy_max: float, up_max: float, down_max: float) -> np.ndarray:
    out = v.copy()
    h = math.hypot(out[0], out[1])
    if h > xy_max > 0:
        out[:2] *= xy_max / h
    out[2] = min(max(out[2], -up_max), down_max)
    return out


class FlightModel:
    """One vehicle's state and the loops that move it; ``param`` reads the live parameters."""

    def __init__(self, dt_s: float, param: ParamLookup) -> None:
        self.dt_s = dt_s
        self.param = param
        self.drift_m_s = np.zeros(3)
        self.drift_offset_m = np.zeros(3)
        self.reset(np.zeros(3), {})

    def reset(self, pos_m: np.ndarray, param_values: dict[str, float]) -> None:
        """Disarmed and at rest at ``pos_m`` (on the ground if z >= 0); the drift stays."""
        self.vehicle = VehicleBatch(
            1, dt_s=self.dt_s, dynamics="px4",
            params=VehicleParams().with_limits_from_params(param_values),
        )
        pos = np.asarray(pos_m, dtype=np.float64).reshape(3).copy()
        pos[2] = min(pos[2], 0.0)
        self.vehicle.reset(np.ones(1, dtype=bool), pos[None, :])
        self.landed = pos[2] >= 0.0
        self.armed = False
        self.yaw_rad = 0.0
        self.yaw_rate_rad_s = 0.0  # the vehicle's (vehicle_angular_velocity z)
        self.yaw_rate_sp_rad_s = 0.0  # the attitude controller's (vehicle_rates_setpoint.yaw)
        # the attitude controller's yaw rate setpoints of the last YAW_RATE_DEAD_TIME_S
        dead_steps = max(1, round(YAW_RATE_DEAD_TIME_S / self.dt_s))
        self._yaw_rate_sp_history: deque[float] = deque([0.0] * dead_steps, maxlen=dead_steps)
        self.yaw_target_rad = 0.0
        self.yaw_free = True  # offboard: no yaw in the setpoint, the target follows the heading
        self.roll_rad = 0.0
        self.pitch_rad = 0.0
        self._fall_vel_m_s = np.zeros(3)
        self._prev_vel_m_s = np.zeros(3)

    def set_limits(self, param_values: dict[str, float]) -> None:
        self.vehicle.set_limits(param_values)

    def set_armed(self, armed: bool) -> None:
        if not armed and self.armed:
            self._fall_vel_m_s = self.vehicle.vel_m_s[0].copy()
        self.armed = armed

    @property
    def position_m(self) -> np.ndarray:
        return self.vehicle.pos_m[0].copy()

    @property
    def velocity_m_s(self) -> np.ndarray:
        if self.landed:
            return np.zeros(3)
        if not self.armed:
            return self._fall_vel_m_s.copy()
        return self.vehicle.vel_m_s[0].copy()

    @property
    def reported_position_m(self) -> np.ndarray:
        """What the estimator reports: the truth plus the injected drift (fault ``drift``)."""
        return self.position_m + self.drift_offset_m

    @property
    def reported_velocity_m_s(self) -> np.ndarray:
        return self.velocity_m_s + self.drift_m_s

    # --- position loops -----------------------------------------------------------------
    def _limits(self) -> tuple[float, float, float]:
        return (self.param("MPC_XY_VEL_MAX", 12.0), self.param("MPC_Z_VEL_MAX_UP", 3.0),
                self.param("MPC_Z_VEL_MAX_DN", 1.5))

    def goto(self, target_m: np.ndarray, xy_max_m_s: float | None = None,
             up_max_m_s: float | None = None) -> np.ndarray:
        """A P position loop, clamped to the auto-mode speeds."""
        e = target_m - self.position_m
        v = np.array([KP_XY_1_S * e[0], KP_XY_1_S * e[1], KP_Z_1_S * e[2]])
        xy_lim, up_lim, dn_lim = self._limits()
        xy = self.param("MPC_XY_CRUISE", 5.0) if xy_max_m_s is None else xy_max_m_s
        up = up_lim if up_max_m_s is None else up_max_m_s
        return clamp_velocity(v, min(xy, xy_lim), up, dn_lim)

    def offboard_command(self, sp: Setpoint | None) -> np.ndarray:
        """Position components through the P loop, velocity components added as they are;
        a setpoint's yaw becomes the yaw target (none: the heading is left free, as on PX4)."""
        if sp is None:
            return np.zeros(3)
        pos_used = ~np.isnan(sp.pos_m)
        vel_used = ~np.isnan(sp.vel_m_s)
        cmd = np.zeros(3)
        if np.any(pos_used):
            target = np.where(pos_used, sp.pos_m, self.position_m)
            cmd = np.where(pos_used, self.goto(target, xy_max_m_s=math.inf), 0.0)
        cmd = cmd + np.where(vel_used, np.nan_to_num(sp.vel_m_s), 0.0)
        self.yaw_free = math.isnan(sp.yaw_rad)
        if not self.yaw_free:
            self.yaw_target_rad = sp.yaw_rad
        return cmd

    def takeoff_command(self, target_m: np.ndarray) -> np.ndarray:
        return self.goto(target_m, up_max_m_s=self.param("MPC_TKO_SPEED", 1.5))

    def land_command(self, hold_target_m: np.ndarray) -> np.ndarray:
        cmd = self.goto(np.array([*hold_target_m[:2], self.position_m[2]]))
        cmd[2] = self.param("MPC_LAND_SPEED", 0.7)
        return cmd

    def hold_command(self, hold_target_m: np.ndarray) -> np.ndarray:
        return np.zeros(3) if self.landed else self.goto(hold_target_m)

    def rtl_command(self, home_m: np.ndarray | None = None) -> np.ndarray:
        """Climb to RTL_RETURN_ALT above home (default: the origin) if far, fly home at that
        altitude, then descend."""
        home_m = np.zeros(3) if home_m is None else home_m
        pos = self.position_m
        rel = pos - home_m
        alt = max(self.param("RTL_RETURN_ALT", 5.0), -rel[2])
        dist = math.hypot(rel[0], rel[1])
        if dist > _RTL_AT_HOME_M:
            if -rel[2] < alt - _RTL_AT_HOME_M and dist > _RTL_CLIMB_FIRST_M:
                return self.goto(np.array([pos[0], pos[1], home_m[2] - alt]))
            return self.goto(np.array([home_m[0], home_m[1], home_m[2] - alt]))
        cmd = self.goto(np.array([home_m[0], home_m[1], pos[2]]))
        cmd[2] = self.param("MPC_LAND_SPEED", 0.7)
        return cmd

    def coast_command(self, hold_z_m: float | None) -> np.ndarray:
        """An operator's centred sticks in a manual mode: no position hold, the vehicle keeps
        its velocity (the velocity response's drag slows it); ``hold_z_m`` holds altitude
        (ALTCTL), None lets the vertical speed coast too (STABILIZED, MANUAL, ACRO)."""
        cmd = self.velocity_m_s
        if hold_z_m is not None:
            cmd[2] = KP_Z_1_S * (hold_z_m - self.position_m[2])
        return cmd

    # --- one physics step -----------------------------------------------------------------
    def step(self, cmd_m_s: np.ndarray | None, yaw_rate_cmd_rad_s: float | None,
             offboard: bool | None = None) -> tuple[bool, bool]:
        """Advance by ``dt_s``: ``cmd_m_s`` is the armed vehicle's velocity command (NED),
        ``yaw_rate_cmd_rad_s`` an offboard yaw-rate feed-forward (None: none). ``offboard``: yaw
        as PX4's attitude controller flies an offboard setpoint (default: when a yaw rate is
        given); otherwise the other modes' loop. Returns (lifted off, touched down) in this step."""
        dt = self.dt_s
        lifted_off = False
        if self.armed:
            cmd = np.zeros(3) if cmd_m_s is None else cmd_m_s
            if self.landed and cmd[2] < TAKEOFF_CLIMB_CMD_M_S:
                self.landed = False
                lifted_off = True
            if not self.landed:
                self.vehicle.step(cmd[None, :])
            if offboard is None:
                offboard = yaw_rate_cmd_rad_s is not None
            self._yaw_step(dt, yaw_rate_cmd_rad_s, offboard)
        elif not self.landed:
            # Disarmed in the air: motors off, the vehicle falls.
            self._fall_vel_m_s[2] += GRAVITY_M_S2 * dt
            self.vehicle.pos_m[0] += self._fall_vel_m_s * dt
        self.drift_offset_m += self.drift_m_s * dt
        touched_down = self._ground_contact()
        self._attitude(dt)
        return lifted_off, touched_down

    def _yaw_step(self, dt_s: float, yaw_rate_ff_rad_s: float | None, offboard: bool) -> None:
        if offboard:
            if self.yaw_free:
                self.yaw_target_rad = self.yaw_rad
            rate_sp = self.attitude_yaw_rate(wrap_pi(self.yaw_target_rad - self.yaw_rad))
            rate_sp += 0.0 if yaw_rate_ff_rad_s is None else yaw_rate_ff_rad_s
            max_rate = math.radians(self.param("MC_YAWRATE_MAX", 200.0))
        else:
            rate_sp = KP_YAW_1_S * wrap_pi(self.yaw_target_rad - self.yaw_rad)
            max_rate = math.radians(self.param("MPC_YAWRAUTO_MAX", 45.0))
        rate_sp = min(max(rate_sp, -max_rate), max_rate) if not self.landed else 0.0
        self.yaw_rate_sp_rad_s = rate_sp
        if offboard and not self.landed:
            delayed_sp = self._yaw_rate_sp_history[0]
            self._yaw_rate_sp_history.append(rate_sp)
            k = 1.0 - math.exp(-dt_s / YAW_RATE_LAG_TAU_S)
            self.yaw_rate_rad_s += k * (delayed_sp - self.yaw_rate_rad_s)
        else:
            # Instantaneous; the rate loop's history starts from this rate on entering offboard.
            self._yaw_rate_sp_history.extend([rate_sp] * len(self._yaw_rate_sp_history))
            self.yaw_rate_rad_s = rate_sp
        self.yaw_rad = wrap_pi(self.yaw_rad + self.yaw_rate_rad_s * dt_s)

    def attitude_yaw_rate(self, yaw_error_rad: float) -> float:
        """PX4's attitude controller's yaw rate setpoint for a pure yaw error (before the rate limit):
        the error scaled by MC_YAW_WEIGHT, the gain MC_YAW_P divided by it."""
        w = min(max(self.param("MC_YAW_WEIGHT", 0.4), 0.0), 1.0)
        gain = self.param("MC_YAW_P", 2.8)
        if w <= 1e-4:  # PX4 leaves the gain undivided then: no yaw control at all
            return 0.0
        return gain / w * 2.0 * math.sin(0.5 * w * yaw_error_rad)

    def _ground_contact(self) -> bool:
        pos = self.vehicle.pos_m[0]
        # Touchdown: below the ground, or on it and not climbing (the dead time keeps a vehicle
        # that is lifting off at z = 0 for a few steps: that is not a landing).
        if self.landed or pos[2] < 0.0 or (pos[2] == 0.0 and self.vehicle.vel_m_s[0, 2] <= 0.0):
            return False
        pos[2] = 0.0
        self.vehicle.reset(np.ones(1, dtype=bool), pos[None, :].copy())
        self._fall_vel_m_s = np.zeros(3)
        self.landed = True
        return True

    def _attitude(self, dt_s: float) -> None:
        v = self.velocity_m_s
        acc = (v - self._prev_vel_m_s) / dt_s
        self._prev_vel_m_s = v
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        a_fwd, a_right = c * acc[0] + s * acc[1], -s * acc[0] + c * acc[1]
        # Tilt to produce the horizontal acceleration, low-passed as a real airframe.
        k = min(1.0, dt_s / _TILT_TAU_S)
        self.pitch_rad += k * (-math.atan2(a_fwd, GRAVITY_M_S2) - self.pitch_rad)
        self.roll_rad += k * (math.atan2(a_right, GRAVITY_M_S2) - self.roll_rad)

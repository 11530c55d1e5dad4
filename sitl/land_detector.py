"""PX4's multicopter land detector and take-off handling, as far as the mock's flights meet them.

Land detector (PX4 ``src/modules/land_detector/MulticopterLandDetector.cpp``,
``LandDetector.cpp``, ``src/lib/hysteresis/hysteresis.cpp``): three chained states, each a
hysteresis that takes 1/3 s (``land_detection_time`` 1 s / 3) to go from false to true and none
to go back:

- ground contact: low thrust, no vertical movement (|vz| < LNDMC_Z_VEL_MAX, x2.5 once landed),
  no horizontal movement (|vxy| <= LNDMC_XY_VEL_MAX), and a commanded descent (vz setpoint >=
  1.1 LNDMC_Z_VEL_MAX) unless already maybe-landed or landed;
- maybe landed: minimum thrust and the ground-contact state;
- landed: the maybe-landed state.

Disarmed, every condition holds (``!_armed || ...``). So a touchdown under descent is detected
about 1 s later, and a take-off the moment thrust rises.

The mock has no thrust; ``Ground.thrust_fraction`` stands in for it: zero before the take-off
ramp (PX4 forces zero thrust then), the ramp's thrust during it, zero on the ground under a
commanded descent in flight (PX4's velocity loop winds down against the ground, and forces
zero thrust once ground contact is detected), hover thrust otherwise. With this stand-in the
"commanded descent" condition never decides alone (low thrust on the ground already needs
one); it is kept because it is PX4's rule.

Take-off (PX4 ``src/modules/mc_pos_control/Takeoff/Takeoff.cpp``, driven from
``MulticopterPositionControl.cpp``): disarmed -> spool-up (COM_SPOOLUP_TIME after arming) ->
ready -> ramp-up (once a climb is wanted) -> flight, and back to ready when landed. During the
ramp the upward velocity limit rises linearly over MPC_TKO_RAMP_T from ``-g / MPC_Z_VEL_P_ACC``
(the velocity that gives zero thrust) to the wanted climb speed, so the vehicle lifts off part
way through the ramp. Before the ramp the thrust is zero: the vehicle stays on the ground.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from sitl.world import GRAVITY_M_S2

if TYPE_CHECKING:
    from sitl.flight_model import FlightModel, ParamLookup
    from sitl.setpoint import Setpoint

LAND_STAGE_S = 1.0 / 3.0  # each stage's false -> true time (land_detection_time 1 s / 3)
_Z_VEL_LANDED_SCALE = 2.5  # the vertical-speed threshold widens once landed
_IN_DESCEND_SCALE = 1.1  # a descent is commanded above 1.1 LNDMC_Z_VEL_MAX
_LOW_THRUST_FRACTION = 0.3  # of hover thrust: "low throttle" (ground contact)
_MIN_THRUST_FRACTION = 0.1  # of hover thrust: "minimum thrust" (maybe landed)

OFFBOARD_WANTS_TAKEOFF_S = 1.0  # mc_pos_control: a setpoint this recent can ask for take-off
_NO_THRUST_CMD_M_S = 10.0  # a downward command: the vehicle is held on the ground

# Take-off states (takeoff_status_s::TAKEOFF_STATE_*), ordered as PX4 compares them.
DISARMED, SPOOLUP, READY_FOR_TAKEOFF, RAMPUP, FLIGHT = 1, 2, 3, 4, 5


class Hysteresis:
    """PX4's ``systemlib::Hysteresis``: a state that changes only after the requested state
    has been asked for continuously for the time set for that direction."""

    def __init__(self, initial: bool, time_from_false_s: float = 0.0,
                 time_from_true_s: float = 0.0) -> None:
        self.state = self._requested = initial
        self.time_from_false_s = time_from_false_s
        self.time_from_true_s = time_from_true_s
        self._t_request_s = -math.inf

    def reset(self, state: bool) -> None:
        self.state = self._requested = state
        self._t_request_s = -math.inf

    def update(self, new_state: bool, now_s: float) -> bool:
        if new_state != self.state:
            if new_state != self._requested:
                self._requested = new_state
                self._t_request_s = now_s
        else:
            self._requested = self.state
        if self._requested != self.state:
            wait_s = self.time_from_true_s if self.state else self.time_from_false_s
            if now_s >= self._t_request_s + wait_s - 1e-9:
                self.state = self._requested
        return self.state


class LandDetector:
    """ground contact -> maybe landed -> landed, with PX4's hysteresis."""

    def __init__(self) -> None:
        self.ground_contact = Hysteresis(True, LAND_STAGE_S)
        self.maybe_landed = Hysteresis(True, LAND_STAGE_S)
        self.landed_h = Hysteresis(True, LAND_STAGE_S)

    def reset(self, landed: bool) -> None:
        for h in (self.ground_contact, self.maybe_landed, self.landed_h):
            h.reset(landed)

    @property
    def landed(self) -> bool:
        return self.landed_h.state

    def update(self, now_s: float, armed: bool, vel_m_s: tuple[float, float, float],
               thrust_fraction: float, in_descend: bool, z_vel_max_m_s: float,
               xy_vel_max_m_s: float) -> None:
        """One land-detector cycle; ``thrust_fraction`` of hover thrust (``thrust_state``)."""
        landed = self.landed_h.state
        z_thr = z_vel_max_m_s * (_Z_VEL_LANDED_SCALE if landed else 1.0)
        moving = abs(vel_m_s[2]) >= z_thr or math.hypot(vel_m_s[0], vel_m_s[1]) > xy_vel_max_m_s
        contact = thrust_fraction <= _LOW_THRUST_FRACTION and not moving
        if not (self.maybe_landed.state or landed):
            contact = contact and in_descend  # ground contact needs a commanded descent
        contact_state = self.ground_contact.update(not armed or contact, now_s)
        maybe = thrust_fraction <= _MIN_THRUST_FRACTION and contact_state
        maybe_state = self.maybe_landed.update(not armed or maybe, now_s)
        self.landed_h.update(not armed or maybe_state, now_s)

    @staticmethod
    def in_descend(vz_setpoint_m_s: float, z_vel_max_m_s: float) -> bool:
        return math.isfinite(vz_setpoint_m_s) and \
            vz_setpoint_m_s >= _IN_DESCEND_SCALE * z_vel_max_m_s


class TakeoffHandling:
    """PX4's ``TakeoffHandling``: the spool-up wait and the take-off ramp."""

    def __init__(self) -> None:
        self.spoolup = Hysteresis(False)
        self.reset(flying=False)

    def reset(self, flying: bool) -> None:
        self.state = FLIGHT if flying else DISARMED
        self.spoolup.reset(flying)
        self.ramp_progress = 1.0 if flying else 0.0

    def update_state(self, armed: bool, landed: bool, want_takeoff: bool, spoolup_s: float,
                     now_s: float) -> None:
        self.spoolup.time_from_false_s = spoolup_s
        spooled = self.spoolup.update(armed, now_s)
        s = self.state
        if s == DISARMED and armed:
            s = SPOOLUP
        if s == SPOOLUP and spooled:
            s = READY_FOR_TAKEOFF
        if s == READY_FOR_TAKEOFF and want_takeoff:
            s = RAMPUP
            self.ramp_progress = 0.0
        if s == RAMPUP and self.ramp_progress >= 1.0:
            s = FLIGHT
        if s == FLIGHT and landed:
            s = READY_FOR_TAKEOFF
        self.state = s if armed else DISARMED

    def update_ramp(self, dt_s: float, desired_up_m_s: float, ramp_s: float,
                    vel_p_acc: float) -> float:
        """The upward velocity limit (m/s, positive up; negative: pushed down)."""
        vz_init = -GRAVITY_M_S2 / max(vel_p_acc, 0.01)
        if self.state < RAMPUP:
            return vz_init
        if self.state == RAMPUP:
            self.ramp_progress = self.ramp_progress + dt_s / ramp_s if ramp_s > dt_s else 1.0
            if self.ramp_progress < 1.0:
                return vz_init + self.ramp_progress * (desired_up_m_s - vz_init)
        return desired_up_m_s

    @staticmethod
    def thrust_fraction(up_limit_m_s: float, vel_p_acc: float) -> float:
        """Hover-thrust fraction a vehicle at rest on the ground gets from an upward velocity
        setpoint (PX4's velocity P loop: the ramp starts at zero thrust)."""
        return max(0.0, 1.0 + up_limit_m_s * vel_p_acc / GRAVITY_M_S2)


class Ground:
    """The take-off handling and the land detector around one ``FlightModel``: what the
    commander's tick asks of them."""

    def __init__(self, flight: FlightModel, param: ParamLookup) -> None:
        self.flight = flight
        self.param = param
        self.land = LandDetector()
        self.takeoff = TakeoffHandling()
        self.up_limit_m_s = 0.0

    def reset(self, flying: bool) -> None:
        self.land.reset(landed=not flying)
        self.takeoff.reset(flying=flying)

    def disarmed(self, t_s: float) -> None:
        self.takeoff.update_state(False, self.land.landed, False,
                                  self.param("COM_SPOOLUP_TIME", 1.0), t_s)

    def limit(self, cmd: np.ndarray, mode: str, sp: Setpoint | None, t_s: float) -> np.ndarray:
        """mc_pos_control's take-off handling of an armed vehicle's velocity command: no
        thrust before the ramp (or on the ground in flight, once ground contact is detected),
        and the ramp's upward velocity limit."""
        f, tk = self.flight, self.takeoff
        tk.update_state(True, self.land.landed, self._wants_takeoff(cmd, mode, sp, t_s),
                        self.param("COM_SPOOLUP_TIME", 1.0), t_s)
        desired_up = self.param("MPC_TKO_SPEED", 1.5) if mode == "TAKEOFF" \
            else self.param("MPC_Z_VEL_MAX_UP", 3.0)
        self.up_limit_m_s = tk.update_ramp(f.dt_s, desired_up, self.param("MPC_TKO_RAMP_T", 3.0),
                                           self.param("MPC_Z_VEL_P_ACC", 4.0))
        if tk.state < RAMPUP or (tk.state == FLIGHT and self.land.ground_contact.state
                                 and f.landed):
            return np.array([0.0, 0.0, _NO_THRUST_CMD_M_S])
        out = cmd.copy()
        out[2] = max(out[2], -self.up_limit_m_s)
        return out

    def _wants_takeoff(self, cmd: np.ndarray, mode: str, sp: Setpoint | None,
                       t_s: float) -> bool:
        if mode == "TAKEOFF":
            return True
        if mode == "OFFBOARD":  # MulticopterPositionControl: want_takeoff in offboard
            if sp is None or t_s >= sp.t_s + OFFBOARD_WANTS_TAKEOFF_S:
                return False
            pos_z = sp.pos_m[2]
            return bool((math.isfinite(pos_z) and pos_z < self.flight.position_m[2])
                        or (math.isfinite(sp.vel_m_s[2]) and sp.vel_m_s[2] < 0.0)
                        or (math.isfinite(sp.acc_m_s2[2]) and sp.acc_m_s2[2] < 0.0))
        return bool(cmd[2] < 0.0) and mode not in ("HOLD", "LAND")

    def _descending(self, cmd: np.ndarray | None) -> bool:
        return cmd is not None and LandDetector.in_descend(float(cmd[2]),
                                                           self.param("LNDMC_Z_VEL_MAX", 0.25))

    def thrust_fraction(self, cmd: np.ndarray | None) -> float:
        """The stand-in for thrust (module docstring), as a fraction of hover thrust."""
        f, tk = self.flight, self.takeoff
        if not f.armed or cmd is None or tk.state < RAMPUP:
            return 0.0
        if f.landed and tk.state == RAMPUP:
            return tk.thrust_fraction(min(self.up_limit_m_s, -float(cmd[2])),
                                      self.param("MPC_Z_VEL_P_ACC", 4.0))
        if f.landed and self._descending(cmd):
            return 0.0
        return 1.0

    def update(self, t_s: float, cmd: np.ndarray | None) -> str | None:
        """One land-detector cycle after the physics step: "takeoff", "landed" or None."""
        f = self.flight
        was_landed = self.land.landed
        self.land.update(t_s, f.armed, tuple(f.velocity_m_s), self.thrust_fraction(cmd),
                         self._descending(cmd), self.param("LNDMC_Z_VEL_MAX", 0.25),
                         self.param("LNDMC_XY_VEL_MAX", 1.5))
        if was_landed and not self.land.landed:
            return "takeoff"
        if self.land.landed and not was_landed:
            return "landed"
        return None

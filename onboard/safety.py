"""The safety layer: the policy proposes, this disposes. Pure functions of the tick's inputs.

Order of checks each tick (the first that fires decides):

1. vehicle state not finite -> zero velocity, Hold ("state_nonfinite").
2. outside the course box -> zero velocity, Hold ("geofence_breach", F16).
3. detection age of the target > ``coast_s + lost_zero_s`` -> Hold ("detection_lost", F5);
   > ``coast_s`` -> zero velocity ("detection_stale"); in between the tracker's prediction is
   flown and the tick is marked ``coasting`` (F4).
4. command not finite -> zero velocity and a count; ``max_nonfinite`` in a row -> Hold (F10).
5. clamp: horizontal speed to min(v_max, MPC_XY_VEL_MAX), climb to MPC_Z_VEL_MAX_UP, descent to
   MPC_Z_VEL_MAX_DN.
6. soft geofence: per axis, the speed towards a face of the box is limited to
   ``sqrt(2 a (d - margin))`` where d is the distance to that face, so the vehicle can always
   stop inside (the v^2/2a braking distance plus a margin).

"Hold" here is a request: the daemon stops offboard and never re-enters it by itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from onboard.course import Box
from onboard.params import VelocityLimits


@dataclass(frozen=True)
class SafetyConfig:
    limits: VelocityLimits
    v_max_m_s: float
    world_min_m: tuple[float, float, float]
    world_max_m: tuple[float, float, float]
    geofence_margin_m: float = 0.5
    brake_accel_m_s2: float = 2.0
    max_nonfinite: int = 3
    coast_s: float = 0.6
    lost_zero_s: float = 0.5

    @classmethod
    def from_box(
        cls, box: Box, limits: VelocityLimits, v_max_m_s: float, **kw: float
    ) -> SafetyConfig:
        return cls(limits=limits, v_max_m_s=v_max_m_s, world_min_m=box.min_m, world_max_m=box.max_m,
                   **kw)  # type: ignore[arg-type]

    def __post_init__(self) -> None:
        if not (math.isfinite(self.v_max_m_s) and self.v_max_m_s > 0):
            raise ValueError(f"v_max_m_s: must be > 0, got {self.v_max_m_s}")
        if self.max_nonfinite < 1:
            raise ValueError(f"max_nonfinite: must be >= 1, got {self.max_nonfinite}")
        if not self.brake_accel_m_s2 > 0:
            raise ValueError(f"brake_accel_m_s2: must be > 0, got {self.brake_accel_m_s2}")


@dataclass(frozen=True)
class Decision:
    velocity_m_s: tuple[float, float, float]  # always finite and within the limits
    hold: bool
    reason: str  # "ok", "coasting", "clamped", "fenced", or what asked for Hold/zero
    coasting: bool


ZERO = (0.0, 0.0, 0.0)


class Safety:
    """Keeps the few counters the checks need (non-finite streak, totals for the log)."""

    def __init__(self, cfg: SafetyConfig) -> None:
        self.cfg = cfg
        self.nonfinite_streak = 0
        self.nonfinite_total = 0
        self.clamped_total = 0
        self.fenced_total = 0

    def reset_streaks(self) -> None:
        self.nonfinite_streak = 0

    def _clamp(self, v: list[float]) -> list[float]:
        lim = self.cfg.limits
        vh_max = min(self.cfg.v_max_m_s, lim.xy_m_s)
        out = list(v)
        h = math.hypot(out[0], out[1])
        if h > vh_max:
            out[0] *= vh_max / h
            out[1] *= vh_max / h
        out[2] = min(max(out[2], -lim.up_m_s), lim.down_m_s)  # NED: negative z is up
        return out

    def _fence(self, pos: list[float], v: list[float]) -> list[float]:
        a, margin = self.cfg.brake_accel_m_s2, self.cfg.geofence_margin_m
        lo, hi = self.cfg.world_min_m, self.cfg.world_max_m
        out = list(v)
        for i in range(3):
            if out[i] > 0.0:
                room = hi[i] - pos[i] - margin
            elif out[i] < 0.0:
                room = pos[i] - lo[i] - margin
            else:
                continue
            v_ok = math.sqrt(2.0 * a * room) if room > 0.0 else 0.0
            if abs(out[i]) > v_ok:
                out[i] = math.copysign(v_ok, out[i])
        return out

    def decide(
        self,
        command_m_s: np.ndarray | None,
        drone_pos_m: np.ndarray,
        drone_vel_m_s: np.ndarray,
        detection_age_s: float,
    ) -> Decision:
        """``command_m_s`` None means the policy could not be run (no observation)."""
        # Plain floats: this runs every tick and numpy's per-call overhead dominates at size 3.
        pos = [float(x) for x in drone_pos_m]
        vel = [float(x) for x in drone_vel_m_s]
        if not all(math.isfinite(x) for x in (*pos, *vel)):
            return Decision(ZERO, True, "state_nonfinite", False)
        lo, hi = self.cfg.world_min_m, self.cfg.world_max_m
        if any(pos[i] < lo[i] or pos[i] > hi[i] for i in range(3)):
            return Decision(ZERO, True, "geofence_breach", False)
        c = self.cfg
        age = detection_age_s if not math.isnan(detection_age_s) else math.inf
        if age > c.coast_s + c.lost_zero_s:
            return Decision(ZERO, True, "detection_lost", False)
        if age > c.coast_s:
            return Decision(ZERO, False, "detection_stale", False)
        coasting = age > 0.0
        cmd = None if command_m_s is None else [float(x) for x in command_m_s]
        if cmd is None or len(cmd) != 3 or not all(math.isfinite(x) for x in cmd):
            self.nonfinite_streak += 1
            self.nonfinite_total += 1
            hold = self.nonfinite_streak >= c.max_nonfinite
            return Decision(ZERO, hold, "policy_nonfinite", coasting)
        self.nonfinite_streak = 0
        clamped = self._clamp(cmd)
        fenced = self._fence(pos, clamped)
        reason = "coasting" if coasting else "ok"
        if fenced != clamped:
            self.fenced_total += 1
            reason = "fenced"
        elif clamped != cmd:
            self.clamped_total += 1
            reason = "clamped"
        return Decision((fenced[0], fenced[1], fenced[2]), False, reason, coasting)

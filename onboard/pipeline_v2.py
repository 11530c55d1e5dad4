"""Contract v2's control tick (``onboard.contract_v2``): any course, in the target gate's frame.

:class:`PipelineV2` is :class:`onboard.pipeline.Pipeline` (trackers, deferred tracker work,
safety, the fly-through after the last gate, ``warm``) with four stages changed:

1. trackers, per gate: the CV filter for a static gate; for a swinging gate the kind the policy
   was trained with. A pendulum EKF runs in the gate's nominal frame (:class:`GateFrameTracker`):
   it is fed ``R^T (z - pivot)`` with its pivot at the origin, where a gate at any heading swings
   exactly as a v1 gate swings in the world's y-z plane, and its predictions are rotated back.
   ``onboard.estimation`` is unchanged.
2. target selection: gate k is passed when the drone's segment since the last tick crosses the
   gate's plane forwards along its normal (``gateframe.crossing`` against the tracker's estimate,
   or the nominal centre before the first detection), as the environment counts a pass, or when
   the estimated centre is within ``reach_radius_m`` (v1's rule). Crossing off centre still moves
   the target on (turning back would be worse); the outcome and miss go to the log. The new
   target's detection age (what the safety layer's coast and lost limits read) counts at most
   from the switch: on a turning course the next gate may have been seen long ago and then left
   the camera's view, and the vehicle must get the time to turn to it (v1 gives a gate never
   seen the same).
3. observation: :func:`observation_scalar`, contract v2's ``observation_batch`` for one drone on
   plain floats (bit-identical, tested), with R the target's nominal rotation (course heading
   and tilt, no swing), the next gate's nominal offset and normal, and the last flag. Action:
   :func:`action_to_velocity_scalar`, ``contract_v2.action_to_velocity_batch`` likewise (with
   one drone, numpy's per-call overhead would be most of the tick's cost).
4. yaw: each tick the rule, ``contract_v2.yaw_setpoint_rad`` (:func:`yaw_setpoint_scalar`): face
   the target's predicted centre (near it, the gate's heading), rate-limited to
   ``yaw_rate_max_rad_s`` = min(contract v2's 90 deg/s, the vehicle's ``MPC_YAWRAUTO_MAX``).
   Before ``begin_flight`` the rule steps from the measured yaw each tick (nothing is commanded,
   so nothing accumulates); in flight from the last setpoint. A held tick, and every tick after
   the last gate, keeps the yaw where it is.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from onboard import contract, contract_v2, gateframe
from onboard.course import Course
from onboard.estimation import PendulumEKFConfig, Tracker, TrackerConfig, make_tracker
from onboard.pipeline import Measurement, Pipeline, Policy, TickOutput
from onboard.policy import V2_SCENARIO
from onboard.safety import Safety

Rows = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


def _rows(R: np.ndarray) -> Rows:
    r = R.tolist()
    return ((r[0][0], r[0][1], r[0][2]), (r[1][0], r[1][1], r[1][2]), (r[2][0], r[2][1], r[2][2]))


def _to_gate(R: Rows, v: list[float]) -> list[float]:
    """R^T v, summed as ``contract_v2.observation_batch``'s numpy sum does, bit for bit: from
    +0.0 (its identity, which also decides the sign of a zero), in index order."""
    return [0.0 + R[0][i] * v[0] + R[1][i] * v[1] + R[2][i] * v[2] for i in range(3)]


def _to_world(R: Rows, v: list[float]) -> list[float]:
    return [R[i][0] * v[0] + R[i][1] * v[1] + R[i][2] * v[2] for i in range(3)]


def observation_scalar(R: Rows, rel_pos_m: list[float], rel_vel_m_s: list[float],
                       next_offset_m: list[float], next_normal: list[float],
                       is_last: bool) -> np.ndarray | None:
    """``contract_v2.observation_batch`` for one drone, bit for bit, without numpy's per-call
    overhead; None where the batch form raises (a non-finite input it uses)."""
    if is_last:
        next_offset_m = next_normal = [0.0, 0.0, 0.0]
    out: list[float] = []
    for v, scale in ((rel_pos_m, contract.POS_SCALE_M), (rel_vel_m_s, contract.VEL_SCALE_M_S),
                     (next_offset_m, contract.POS_SCALE_M), (next_normal, 1.0)):
        out += [x / scale for x in _to_gate(R, v)]
    if not all(map(math.isfinite, out)):
        return None
    obs = [min(max(x, -1.0), 1.0) for x in out]
    obs.append(1.0 if is_last else 0.0)
    return np.array(obs, dtype=np.float32)


def action_to_velocity_scalar(R: Rows, action: list[float], v_max_m_s: float
                              ) -> tuple[float, float, float]:
    """``contract_v2.action_to_velocity_batch`` for one finite action, bit for bit (tested)."""
    a = [min(max(x, -1.0), 1.0) for x in action]
    norm = math.sqrt(0.0 + a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    if not norm >= contract.MIN_ACTION_NORM:
        return (0.0, 0.0, 0.0)
    d = [x / norm for x in a]
    w = [(0.0 + R[i][0] * d[0] + R[i][1] * d[1] + R[i][2] * d[2]) * v_max_m_s for i in range(3)]
    return (w[0], w[1], w[2])


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def yaw_setpoint_scalar(yaw_now_rad: float, rel_pos_m: list[float], target_heading_rad: float,
                        dt_s: float, rate_max_rad_s: float) -> float:
    """``contract_v2.yaw_setpoint_rad`` for one drone, bit for bit (tested)."""
    horiz_m = math.hypot(rel_pos_m[0], rel_pos_m[1])
    bearing = math.atan2(rel_pos_m[1], rel_pos_m[0])
    desired = bearing if horiz_m >= contract_v2.YAW_FACE_NEAR_M else target_heading_rad
    step = rate_max_rad_s * dt_s
    return _wrap(yaw_now_rad + min(max(_wrap(desired - yaw_now_rad), -step), step))


class GateFrameTracker:
    """A tracker run in one gate's nominal frame (rotation ``R`` gate-to-world, origin ``origin_m``):
    detections go in as ``R^T (z - origin)``, estimates come out rotated back. Same interface
    as the world-frame trackers (``onboard.estimation.Tracker``)."""

    def __init__(self, inner: Tracker, R: Rows, origin_m: tuple[float, float, float]) -> None:
        self.inner = inner
        self._R = R
        self._o = [float(v) for v in origin_m]

    @property
    def initialized(self) -> bool:
        return self.inner.initialized

    @property
    def time_since_update_s(self) -> float:
        return self.inner.time_since_update_s

    @property
    def coasting(self) -> bool:
        return self.inner.coasting

    @property
    def lost(self) -> bool:
        return self.inner.lost

    def _point_in(self, p: Any) -> list[float]:
        return _to_gate(self._R, [float(p[i]) - self._o[i] for i in range(3)])

    def _point_out(self, p: Any) -> np.ndarray:
        w = _to_world(self._R, [float(x) for x in p])
        return np.array([w[i] + self._o[i] for i in range(3)])

    def predict(self, dt_s: float) -> None:
        self.inner.predict(dt_s)

    def update(self, z_m: Any, range_m: float | None = None) -> int:
        # A non-finite detection goes in unrotated: the filter's own checks then give the same
        # code (none / non-finite) they give in the world frame.
        if z_m is None or len(z_m) < 3 or not all(math.isfinite(float(z_m[i])) for i in range(3)):
            return self.inner.update(z_m, range_m)
        return self.inner.update(self._point_in(z_m), range_m)

    @property
    def position_m(self) -> np.ndarray:
        return self._point_out(self.inner.position_m.tolist())

    def predict_ahead(self, tau_s: float) -> tuple[np.ndarray, np.ndarray]:
        pos, vel = self.inner.predict_ahead(tau_s)
        return self._point_out(pos.tolist()), np.array(_to_world(self._R, vel.tolist()))

    def relative_prediction(self, drone_pos_m: Any, drone_vel_m_s: Any, v_max_m_s: float
                            ) -> tuple[np.ndarray, np.ndarray]:
        rel_pos, rel_vel = self.inner.relative_prediction(
            self._point_in(drone_pos_m), _to_gate(self._R, [float(v) for v in drone_vel_m_s]),
            v_max_m_s)
        return (np.array(_to_world(self._R, rel_pos.tolist())),
                np.array(_to_world(self._R, rel_vel.tolist())))

    def copy(self) -> GateFrameTracker:
        return GateFrameTracker(self.inner.copy(), self._R, (self._o[0], self._o[1], self._o[2]))


class PipelineV2(Pipeline):
    """One contract-v2 control tick (module docstring); ``TickOutput.yaw_deg`` is the yaw rule's
    setpoint and ``crossings`` the target's plane crossings, (gate, outcome, miss m)."""

    def __init__(
        self,
        course: Course,
        policy: Policy,
        safety: Safety,
        tracker_cfg: TrackerConfig | None = None,
        v_max_m_s: float = contract.V_MAX_M_S,
        fly_through_s: float = 0.0,
        tracker_kind: str = "cv",
        ekf_cfg: PendulumEKFConfig | None = None,
        yaw_rate_max_rad_s: float = contract_v2.YAW_RATE_MAX_RAD_S,
    ) -> None:
        super().__init__(course, V2_SCENARIO, policy, safety, tracker_cfg, v_max_m_s,
                         fly_through_s, tracker_kind, ekf_cfg)
        gates = course.gates
        self._R = contract_v2.gate_rotation(np.array([g.heading_rad for g in gates]),
                                            np.array([g.tilt_rad for g in gates]))
        self._R_rows = [_rows(R) for R in self._R]
        self._normal = [(r[0][0], r[1][0], r[2][0]) for r in self._R_rows]
        self._heading_rad = [g.heading_rad for g in gates]
        self._next_offset: list[list[float]] = []
        self._next_normal: list[list[float]] = []
        for k in range(self.n_gates):
            j = min(k + 1, self.n_gates - 1)  # the last gate's next fields are ignored (zeros)
            self._next_offset.append([self._nominal[j][i] - self._nominal[k][i] for i in range(3)])
            self._next_normal.append(list(self._normal[j]))
        self.trackers = [self._gate_tracker(k, ekf_cfg) for k in range(self.n_gates)]
        self.yaw_rate_max_rad_s = float(yaw_rate_max_rad_s)
        self._prev_pos: list[float] | None = None
        self._yaw_sp_rad: float | None = None
        self._flying = False
        self._crossings: list[list[Any]] = []
        self._t_s = 0.0  # this tick's time, for the detection age after a switch

    def _gate_tracker(self, k: int, ekf_cfg: PendulumEKFConfig | None) -> Tracker:
        g = self.course.gates[k]
        if g.swinging and self.tracker_kind == "pendulum_ekf":
            ekf = make_tracker("pendulum_ekf", self.tracker_cfg, (0.0, 0.0, 0.0), ekf_cfg)
            return GateFrameTracker(ekf, self._R_rows[k], g.pivot_m)
        return make_tracker("cv", self.tracker_cfg)

    def set_yaw_rate_limit(self, vehicle_max_deg_s: float | None) -> float:
        """min(contract v2's limit, the vehicle's ``MPC_YAWRAUTO_MAX``) in rad/s; a missing or
        non-positive vehicle value leaves contract v2's. Returns the limit now in force."""
        rate = contract_v2.YAW_RATE_MAX_RAD_S
        if vehicle_max_deg_s is not None and math.isfinite(vehicle_max_deg_s) \
                and vehicle_max_deg_s > 0.0:
            rate = min(rate, math.radians(vehicle_max_deg_s))
        self.yaw_rate_max_rad_s = rate
        return rate

    def begin_flight(self) -> None:
        super().begin_flight()
        self._flying = True
        self._yaw_sp_rad = None  # the first commanded yaw steps from the vehicle's own

    # -- target -------------------------------------------------------------------------------
    def _centre_estimate(self, k: int) -> list[float]:
        self._bring(k)
        tr = self.trackers[k]
        return tr.position_m.tolist() if tr.initialized else list(self._nominal[k])

    def _crossed(self, k: int, p0: list[float], p1: list[float]) -> bool:
        """Whether p0 -> p1 crossed gate k's plane forwards (a pass or an off-centre crossing);
        a plain-float side test first, ``gateframe.crossing`` only when it did."""
        c = self._centre_estimate(k)
        n = self._normal[k]
        x0 = sum((p0[i] - c[i]) * n[i] for i in range(3))
        x1 = sum((p1[i] - c[i]) * n[i] for i in range(3))
        if not (x0 < 0.0 <= x1):
            return False
        cr = gateframe.crossing(np.array(p0), np.array(p1), np.array(c), np.array(c), self._R[k],
                                self.course.reach_radius_m)
        outcome = int(cr.outcome)
        self._crossings.append([k, gateframe.OUTCOME_NAMES[outcome], float(cr.miss_m)])
        return outcome in (gateframe.PASSED, gateframe.OFF_CENTRE)

    def _relative(self, pos: list[float], vel: list[float]
                  ) -> tuple[list[float], list[float], float]:
        rel_pos, rel_vel, age = super()._relative(pos, vel)
        if math.isfinite(age) and self.target_since_s is not None:
            age = min(age, self._t_s - self.target_since_s)
        return rel_pos, rel_vel, age

    def _passed(self, k: int, pos: list[float]) -> bool:
        """Gate ``k``'s plane crossed along its normal since the last tick (``_crossed``)."""
        return self._prev_pos is not None and self._crossed(k, self._prev_pos, pos)

    def _select_target(self, t_s: float, pos: list[float]) -> list[int]:
        passed = super()._select_target(t_s, pos)
        self._prev_pos = pos
        return passed

    # -- observation, action, yaw -------------------------------------------------------------
    def _command(self, rel_pos: list[float], rel_vel: list[float]
                 ) -> tuple[int, list[float] | None, list[float] | None,
                            tuple[float, float, float] | None]:
        k = self.target
        obs = observation_scalar(self._R_rows[k], rel_pos, rel_vel, self._next_offset[k],
                                 self._next_normal[k], k == self.n_gates - 1)
        t2 = time.perf_counter_ns()
        if obs is None:
            return t2, None, None, None
        action = self.policy.act(obs)
        act_l = [float(x) for x in np.atleast_1d(np.asarray(action, dtype=np.float64)).tolist()]
        if len(act_l) != contract_v2.ACT_DIM or not all(map(math.isfinite, act_l)):
            return t2, obs.tolist(), act_l, (math.nan, math.nan, math.nan)
        return t2, obs.tolist(), act_l, action_to_velocity_scalar(self._R_rows[k], act_l,
                                                                  self.v_max_m_s)

    def _yaw_deg(self, rel_pos: list[float] | None, hold: bool) -> float:
        now = self._yaw_sp_rad if self._yaw_sp_rad is not None else self._yaw_meas_rad
        if rel_pos is None or hold or not all(map(math.isfinite, rel_pos)) \
                or not math.isfinite(now):
            sp = now
        else:
            sp = yaw_setpoint_scalar(now, rel_pos, self._heading_rad[self.target], contract.DT_S,
                                     self.yaw_rate_max_rad_s)
        if self._flying and math.isfinite(sp):
            self._yaw_sp_rad = sp
        return math.degrees(sp) if math.isfinite(sp) else 0.0

    def _tick(self, t_s: float, drone_pos_m: np.ndarray, drone_vel_m_s: np.ndarray,
              measurements: list[Measurement]) -> TickOutput:
        self._crossings = []
        self._t_s = t_s
        out = super()._tick(t_s, drone_pos_m, drone_vel_m_s, measurements)
        out.crossings = self._crossings
        return out

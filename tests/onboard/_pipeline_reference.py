"""The onboard pipeline as it was before the plain-float rewrite (numpy ``BatchedTracker``,
``contract.observation`` / ``action_to_velocity``), frozen here as the reference the fast
pipeline must match bit for bit (``tests/onboard/test_pipeline.py``). Logs written by either
replay identically with the other. Do not "fix" this file: it is the old behaviour."""

from __future__ import annotations

import math
import time

import numpy as np

from onboard import contract
from onboard.contract import ContractError, Scenario
from onboard.course import Course
from onboard.estimator import CODE_NAMES, BatchedTracker, TrackerConfig
from onboard.pipeline import Measurement, Policy, TickOutput, nominal_centre
from onboard.safety import Safety


class ReferencePipeline:
    def __init__(
        self,
        course: Course,
        scenario: Scenario,
        policy: Policy,
        safety: Safety,
        tracker_cfg: TrackerConfig | None = None,
        v_max_m_s: float = contract.V_MAX_M_S,
        fly_through_s: float = 0.0,
    ) -> None:
        self.course = course
        self.scenario = scenario
        self.policy = policy
        self.safety = safety
        self.v_max_m_s = v_max_m_s
        self.fly_through_s = fly_through_s
        self._last_command: np.ndarray | None = None
        self._done_since_s: float | None = None
        self.n_gates = len(course.gates)
        self.tracker = BatchedTracker(
            self.n_gates,
            tracker_cfg
            or TrackerConfig(
                dims=scenario.n_dims,
                meas_noise_m=max(course.detection_noise_m, 1e-3),
                meas_noise_per_m=course.detection_noise_per_m,
                max_coast_s=1e4,  # the safety layer owns detection-age decisions
            ),
        )
        self.gate_x_m = np.array([g.x_m for g in course.gates])
        self.target = 0
        self.target_since_s: float | None = None
        self.tracker_time_s: float | None = None
        self._nan_row = np.full((self.n_gates, 3), math.nan)

    # -- trackers -----------------------------------------------------------------------------
    def _advance(self, t_s: float) -> None:
        if self.tracker_time_s is None:
            self.tracker_time_s = t_s
            return
        dt = t_s - self.tracker_time_s
        if dt > 0.0:
            self.tracker.predict(dt)
            self.tracker_time_s = t_s

    def _fuse(self, measurements: list[Measurement]) -> list[str]:
        """Fuse measurements in capture order; one tracker update per frame (same capture
        time), since one batched update costs the same for one gate as for all."""
        codes: list[str] = []
        frames: dict[float, list[Measurement]] = {}
        for m in sorted(measurements, key=lambda m: m.capture_s):
            if not 0 <= m.gate_index < self.n_gates:
                codes.append("bad_index")
                continue
            frames.setdefault(m.capture_s, []).append(m)
        for capture_s, ms in frames.items():
            self._advance(capture_s)
            z = self._nan_row.copy()
            rng = np.zeros(self.n_gates)
            for m in ms:
                z[m.gate_index] = m.z_world_m
                rng[m.gate_index] = m.range_m if math.isfinite(m.range_m) else math.inf
            out = self.tracker.update(z, rng)
            codes.extend(CODE_NAMES[int(out[m.gate_index])] for m in ms)
        return codes

    def has_track(self, gate_index: int = 0) -> bool:
        return bool(self.tracker.initialized[gate_index])

    # -- target -------------------------------------------------------------------------------
    def _select_target(self, t_s: float, pos: np.ndarray) -> list[int]:
        passed = []
        d = self.scenario.n_dims
        r = self.course.reach_radius_m
        while self.target < self.n_gates:
            k = self.target
            crossed = pos[0] >= self.gate_x_m[k]
            near = bool(self.tracker.initialized[k]) and float(
                np.linalg.norm(self.tracker.p[k, :d] - pos[:d])
            ) <= r
            if not (crossed or near):
                break
            passed.append(k)
            self.target += 1
            self.target_since_s = t_s
        if self.target_since_s is None:
            self.target_since_s = t_s
        return passed

    def _relative(self, pos: np.ndarray, vel: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        """The target's ``relative_prediction`` (see ``BatchedTracker.relative_prediction``),
        computed for the target row only: the batched call costs ~50 us for all rows, this ~5.
        Same formula (tau = |p - drone| / v_max over the tracked axes); a test checks both agree.
        """
        k = self.target
        if self.tracker.initialized[k]:
            d = self.scenario.n_dims
            p = self.tracker.p[k]
            v = self.tracker.v[k]
            dist = math.sqrt(sum((float(p[i]) - float(pos[i])) ** 2 for i in range(d)))
            tau = dist / self.v_max_m_s
            rel_pos = np.zeros(3)
            rel_vel = np.zeros(3)
            for i in range(d):
                rel_pos[i] = (float(p[i]) + tau * float(v[i])) - float(pos[i])
                rel_vel[i] = float(v[i]) - float(vel[i])
            return rel_pos, rel_vel, float(self.tracker.time_since_update_s[k])
        rel = nominal_centre(self.course, k) - pos
        if self.scenario.n_dims == 2:
            rel[2] = 0.0
        return rel, -vel, math.inf

    # -- the tick -----------------------------------------------------------------------------
    def begin_flight(self) -> None:
        """Counters that must not carry over from the pre-flight ticks."""
        self.safety.reset_streaks()

    def tick(
        self,
        t_s: float,
        drone_pos_m: np.ndarray,
        drone_vel_m_s: np.ndarray,
        measurements: list[Measurement],
    ) -> TickOutput:
        t0 = time.perf_counter_ns()
        pos = np.asarray(drone_pos_m, dtype=np.float64).reshape(3)
        vel = np.asarray(drone_vel_m_s, dtype=np.float64).reshape(3)
        codes = self._fuse(measurements)
        self._advance(t_s)
        t1 = time.perf_counter_ns()
        passed = self._select_target(t_s, pos) if np.all(np.isfinite(pos)) else []
        est = self.tracker.p.copy()
        est[~self.tracker.initialized] = math.nan
        gate_est = [[float(x) for x in row] for row in est]
        if self.target >= self.n_gates:
            return self._after_last_gate(t_s, pos, vel, passed, codes, gate_est, (t1 - t0) / 1e3)
        rel_pos, rel_vel, age = self._relative(pos, vel)
        if not math.isfinite(age):
            assert self.target_since_s is not None
            age = t_s - self.target_since_s
        obs_l = act_l = None
        command: np.ndarray | None = None
        try:
            obs = contract.observation(self.scenario, rel_pos, rel_vel)
        except ContractError:
            obs = None
        t2 = time.perf_counter_ns()
        if obs is not None:
            action = self.policy.act(obs)
            a = np.atleast_1d(np.asarray(action, dtype=np.float64))
            obs_l = [float(x) for x in obs]
            act_l = [float(x) for x in a]
            if np.all(np.isfinite(a)):
                command = contract.action_to_velocity(self.scenario, action, self.v_max_m_s)
            else:
                command = np.full(3, math.nan)
        t3 = time.perf_counter_ns()
        d = self.safety.decide(command, pos, vel, age)
        if not d.hold and d.velocity_m_s != (0.0, 0.0, 0.0):
            self._last_command = np.array(d.velocity_m_s)
        t4 = time.perf_counter_ns()
        lat = {"tracker": (t1 - t0) / 1e3, "policy": (t3 - t2) / 1e3, "safety": (t4 - t3) / 1e3,
               "total": (t4 - t0) / 1e3}
        return TickOutput(d.velocity_m_s, d.hold, d.reason, d.coasting, self.target, False, passed,
                          obs_l, act_l, age, codes, gate_est, lat)

    def _after_last_gate(self, t_s: float, pos: np.ndarray, vel: np.ndarray, passed: list[int],
                         codes: list[str], gate_est: list[list[float]],
                         tracker_us: float) -> TickOutput:
        """Keep the last command for ``fly_through_s``: the target switch may happen up to
        ``reach_radius_m`` before the gate plane, and stopping there would stop short of it."""
        if self._done_since_s is None:
            self._done_since_s = t_s
        lat = {"tracker": tracker_us}
        if self._last_command is not None and t_s - self._done_since_s < self.fly_through_s:
            d = self.safety.decide(self._last_command, pos, vel, 0.0)
            return TickOutput(d.velocity_m_s, d.hold, "fly_through", False, self.target, False,
                              passed, None, None, 0.0, codes, gate_est, lat)
        return TickOutput((0.0, 0.0, 0.0), False, "done", False, self.target, True, passed,
                          None, None, 0.0, codes, gate_est, lat)

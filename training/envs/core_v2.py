"""The batched gate world under contract v2 (issue 12): gates at any pose, the vehicle's yaw,
the camera's field of view in the body frame, passes along each gate's normal.

``GatesCoreV2`` has ``GatesCore``'s interface (``reset(mask)``, ``step(actions)``, the state
arrays ``core_infos`` reads), so ``GatesEnv`` and ``GatesVecEnv`` run either. The v1 core and its
world rules are untouched; ``EnvConfig.contract`` picks the core (``make_core``).

World rules (v2):

* Gates come from ``GateMotions`` with each gate's heading and tilt; a swinging gate swings in
  its own plane about its pivot, a static one stands at its centre. Static and swinging mix.
  ``scenario.gates == "static"`` freezes every swing (the middle rod, upright).
* Each copy flies its own course (``CourseBatch``), padded to ``n_gates`` slots by repeating its
  last gate (a padded slot is never a target). ``random_courses`` draws a new course per episode
  from ``training.envs.random_course`` (training seeds, or the held-out ones).
* Yaw is state: ``contract_v2.yaw_setpoint_rad`` moves it every step, before the move, from the
  observation's own prediction of the target (what the daemon does); the vehicle holds the
  setpoint. The start yaw is the bearing to gate 1's nominal centre.
* Detection and the FOV rule work in the camera frame: the camera looks along body +x, level
  (``course.camera``'s FOV and range; the mount's rotation is not modelled). Beyond
  ``FOV_NEAR_FIELD_M`` the target out of view for longer than ``EnvConfig.fov_grace_s`` in a row
  is the collision "fov".
* Passing: ``gateframe.crossing`` of the step's segment with the target's plane (its nominal
  rotation: the swing stays in the plane) within ``course.reach_radius_m`` of the centre, the
  centre moving linearly over the step. ``OFF_CENTRE`` and ``BACKWARD`` are the collision
  "passed_off_centre"; leaving the copy's world box is "world_box".
* ``yaw_control="action"`` (an experiment, not contract v2): the yaw is the policy's, a 4th
  action component times ``YAW_RATE_MAX_RAD_S``, and the observation gains (sin, cos) of the yaw
  minus the target's heading (15 components).
* Reward as v1: progress to the predicted centre, +30 on the last gate, -30 on a collision.
* The "kf" observation: the CV tracker on every gate; with ``tracker_kind="pendulum_ekf"`` the
  pendulum EKF on the swinging gates, fed the detection in the gate's nominal frame (origin at
  the pivot, axes R^T), its prediction rotated back. "truth" and "raw" as in v1.

Randomness: each reset draws from the copy's own generator, in order, the course seed (random
courses only), the swings (rod, amplitude, ω, phase: one uniform per gate slot each), the start
(3) and the vehicle randomisation (4). Not bit-compatible with the v1 core's stream (it need not
be: v2 worlds are new).
"""

from __future__ import annotations

import math

import numpy as np

from onboard import contract_v2, gateframe
from onboard.contract import DT_S, V_MAX_M_S, time_to_reach_s
from onboard.estimation import BatchedPendulumEKF, BatchedTracker
from sitl.world import GateMotions, Randomisation, VehicleBatch
from training.envs import random_course as rc
from training.envs.core import (
    COLLISION_FOV,
    COLLISION_NONE,
    COLLISION_PASSED_OFF_CENTRE,
    COLLISION_REWARD,
    COLLISION_WORLD_BOX,
    FOV_NEAR_FIELD_M,
    SUCCESS_REWARD,
    EnvConfig,
    StepResult,
    _one_gate_per_row,
    tracker_config,
)
from training.envs.course_batch import CourseBatch
from training.envs.sampling import VEHICLE_FACTORS, _Predrawn
from training.envs.sensing import NoiseBlocks, RawDetections


YAW_CONTROLS = ("rule", "action")


def dims_of(cfg: EnvConfig) -> tuple[int, int]:
    """(observation, action) sizes of a v2 world: the contract's, or with the yaw as action."""
    if cfg.yaw_control == "action":
        return contract_v2.OBS_DIM + 2, contract_v2.ACT_DIM + 1
    return contract_v2.OBS_DIM, contract_v2.ACT_DIM


class GatesCoreV2:
    """N copies of the v2 gate world (see the module docstring). Arrays lead with N."""

    def __init__(self, n: int, cfg: EnvConfig) -> None:
        if n < 1:
            raise ValueError(f"n: must be >= 1, got {n}")
        if cfg.scenario.dims != "3d" or cfg.scenario.actions != "continuous":
            raise ValueError("contract v2: 3D continuous scenarios only, got "
                             f"{cfg.scenario.name}")
        if cfg.yaw_control not in YAW_CONTROLS:
            raise ValueError(f"yaw_control: must be one of {YAW_CONTROLS}, got {cfg.yaw_control!r}")
        self.yaw_action = cfg.yaw_control == "action"
        self.n, self.cfg, self.scenario = n, cfg, cfg.scenario
        self.is_2d = False
        g = rc.MAX_GATES if cfg.random_courses else len(cfg.course.gates)
        self.n_gates = g
        self.courses = CourseBatch(n, g)
        if not cfg.random_courses:
            self.courses.fill(np.ones(n, dtype=bool), [cfg.course] * n)
        self.vehicle = VehicleBatch(n, DT_S, cfg.dynamics,
                                    randomisation=Randomisation() if cfg.randomise else None)
        self.rngs: list[np.random.Generator] = [np.random.default_rng() for _ in range(n)]
        z = np.zeros((n, g))
        self.gates = GateMotions(np.zeros((n, g, 3)), z.copy(), z.copy(), z.copy(), z.copy(),
                                 z.copy(), z.copy())
        self._flat_gates = _one_gate_per_row(self.gates)
        self.t_s = np.zeros(n)
        self.steps = np.zeros(n, dtype=np.int64)
        self.target = np.zeros(n, dtype=np.int64)
        self.gates_passed = np.zeros(n, dtype=np.int64)
        self.success = np.zeros(n, dtype=bool)
        self.collision = np.zeros(n, dtype=np.int8)
        self.miss_m = np.full((n, g), math.nan)
        self.d_prev_m = np.zeros(n)
        self.yaw_rad = np.zeros(n)
        self.out_of_view_s = np.zeros(n)  # how long the target has been out of view, in a row
        self.centres_m = np.zeros((n, g, 3))
        self.rel_true_m = np.zeros((n, g, 3))
        self.rel_pos_m = np.zeros((n, g, 3))
        self.rel_vel_m_s = np.zeros((n, g, 3))
        self._dist_true_m = np.zeros((n, g))
        self._in_view = np.zeros((n, g), dtype=bool)
        self._noise = NoiseBlocks(n, g)
        self._raw = RawDetections(n, g)
        self._arange = np.arange(n)
        self.tracker = BatchedTracker(n * g, tracker_config(cfg))
        self.ekf: BatchedPendulumEKF | None = None
        if cfg.tracker_kind == "pendulum_ekf" and cfg.scenario.gates == "dynamic":
            # In each gate's own frame the pivot is the origin (the measurement is rotated in).
            self.ekf = BatchedPendulumEKF(np.zeros((n * g, 3)), tracker_config(cfg))
        cam = cfg.course.camera
        self._tan_h, self._tan_v, self._range_m = cam.tan_half_fov_h, cam.tan_half_fov_v, cam.range_m
        self._reach_m = cfg.course.reach_radius_m
        self._seed_lo, self._seed_hi = rc.seed_range(cfg.course_seeds == "heldout")

    # ------------------------------------------------------------------------------------------
    # Public state

    @property
    def pos_m(self) -> np.ndarray:
        return self.vehicle.pos_m

    @property
    def vel_m_s(self) -> np.ndarray:
        return self.vehicle.vel_m_s

    @property
    def target_rotation(self) -> np.ndarray:
        """The targets' nominal gate-to-world rotations (N, 3, 3)."""
        return self.courses.rotation[self._arange, self.target]

    def observation(self) -> np.ndarray:
        """The contract-v2 observation (N, 13) of the current target."""
        idx, t, cb = self._arange, self.target, self.courses
        nxt = np.minimum(t + 1, self.n_gates - 1)
        obs = contract_v2.observation_batch(
            cb.rotation[idx, t],
            self.rel_pos_m[idx, t],
            self.rel_vel_m_s[idx, t],
            cb.nominal_m[idx, nxt] - cb.nominal_m[idx, t],
            cb.rotation[idx, nxt, :, 0],
            t >= cb.n_gates - 1,
        )
        if not self.yaw_action:
            return obs
        rel_yaw = self.yaw_rad - cb.heading_rad[idx, t]
        return np.concatenate([obs, np.stack([np.sin(rel_yaw), np.cos(rel_yaw)], axis=1)],
                              axis=1).astype(np.float32)

    # ------------------------------------------------------------------------------------------
    # Reset and step

    def reset(self, mask: np.ndarray) -> np.ndarray:
        mask = np.asarray(mask, dtype=bool)
        rows = np.flatnonzero(mask)
        if rows.size:
            self._draw_episodes(mask, rows)
        self._noise.discard(mask)
        for arr, v in ((self.t_s, 0.0), (self.steps, 0), (self.target, 0),
                       (self.gates_passed, 0), (self.success, False),
                       (self.collision, COLLISION_NONE), (self.miss_m, math.nan),
                       (self.out_of_view_s, 0.0)):
            arr[mask] = v
        rows_g = np.repeat(mask, self.n_gates)
        self.tracker.reset(rows_g)
        if self.ekf is not None:
            self.ekf.reset(rows_g)
        self._raw.reset(mask)
        first = self.courses.nominal_m[mask, 0] - self.vehicle.pos_m[mask]
        self.yaw_rad[mask] = np.arctan2(first[:, 1], first[:, 0])
        self._refresh_truth()
        self._sense(mask, predict=False)
        self.d_prev_m[mask] = np.linalg.norm(self.rel_pos_m[mask, 0], axis=1)
        return self.observation()

    def _draw_episodes(self, mask: np.ndarray, rows: np.ndarray) -> None:
        """Course (random courses), swings, start and vehicle of the new episodes in ``rows``."""
        cb, g = self.courses, self.n_gates
        rngs = [self.rngs[i] for i in rows]
        if self.cfg.random_courses:
            seeds = [int(r.integers(self._seed_lo, self._seed_hi)) for r in rngs]
            cb.fill(mask, [rc.random_course(s) for s in seeds])
        n_vehicle = len(VEHICLE_FACTORS) if self.cfg.randomise else 0
        u = np.stack([r.random(4 * g + 3 + n_vehicle) for r in rngs])
        rod, amp, omega, phase = (u[:, j * g:(j + 1) * g] for j in range(4))
        lo, hi = cb.swing_lo[mask], cb.swing_hi[mask]  # (m, 4, G)
        rod, amp, omega, phase = (lo[:, j] + (hi[:, j] - lo[:, j]) * x
                                  for j, x in enumerate((rod, amp, omega, phase)))
        if self.cfg.omega_rad_s is not None:
            omega = np.where(cb.swinging[mask], self.cfg.omega_rad_s, 0.0)
        if self.scenario.gates == "static":
            rod = 0.5 * (lo[:, 0] + hi[:, 0])
            amp = np.zeros_like(amp)
        self.gates.assign(mask, GateMotions(cb.pivot_m[mask], rod, amp, omega, phase,
                                            cb.heading_rad[mask], cb.tilt_rad[mask]))
        s = u[:, 4 * g:4 * g + 3]
        if self.scenario.start == "random":
            start = cb.start_lo[mask] + (cb.start_hi[mask] - cb.start_lo[mask]) * s
        else:
            start = cb.start_fixed[mask]
        vehicle = _Predrawn(u[:, 4 * g + 3:]) if self.cfg.randomise else None
        self.vehicle.reset(mask, start, vehicle)  # type: ignore[arg-type]

    def step(self, actions: np.ndarray) -> StepResult:
        """Advance every copy by ``DT_S`` with gate-frame actions (N, 3)."""
        idx, cb = self._arange, self.courses
        target = self.target
        R = cb.rotation[idx, target]
        a = np.asarray(actions, dtype=np.float64).reshape(self.n, -1)
        if self.yaw_action:
            rate = np.clip(np.nan_to_num(a[:, 3]), -1.0, 1.0) * contract_v2.YAW_RATE_MAX_RAD_S
            self.yaw_rad = contract_v2.wrap_rad(self.yaw_rad + rate * DT_S)
        else:
            self.yaw_rad = contract_v2.yaw_setpoint_rad(
                self.yaw_rad, self.rel_pos_m[idx, target], cb.heading_rad[idx, target])
        cmd = contract_v2.action_to_velocity_batch(R, a[:, :3], V_MAX_M_S)
        p0 = self.vehicle.pos_m.copy()
        c0 = self.centres_m[idx, target].copy()
        self.vehicle.step(cmd)
        self.t_s += DT_S
        self.steps += 1
        self._refresh_truth()
        self._sense(np.ones(self.n, dtype=bool), predict=True)

        cross = gateframe.crossing(p0, self.vehicle.pos_m, c0, self.centres_m[idx, target], R,
                                   self._reach_m)
        reached = cross.outcome == gateframe.PASSED
        off_centre = (cross.outcome == gateframe.OFF_CENTRE) | (
            cross.outcome == gateframe.BACKWARD)
        d_all = np.sqrt((self.rel_pos_m * self.rel_pos_m).sum(axis=2))
        reward = self.d_prev_m - d_all[idx, target]
        self.miss_m[reached, target[reached]] = cross.miss_m[reached]
        self.gates_passed += reached
        won = reached & (target == cb.n_gates - 1)
        advance = reached & ~won
        self.target = target + advance
        self.out_of_view_s[advance] = 0.0
        self.success |= won

        collision = self._collisions(~reached, off_centre)
        self.collision = collision
        crashed = collision != COLLISION_NONE
        reward[won] = SUCCESS_REWARD
        reward[crashed] = COLLISION_REWARD
        terminated = won | crashed
        truncated = ~terminated & (self.steps >= self.cfg.max_episode_steps)
        self.d_prev_m = d_all[idx, self.target]
        return StepResult(self.observation(), reward, terminated, truncated)

    # ------------------------------------------------------------------------------------------
    # Internals

    def _refresh_truth(self) -> None:
        self.centres_m = self.gates.centres_m(self.t_s)
        self.rel_true_m = self.centres_m - self.vehicle.pos_m[:, None, :]

    def in_camera_view(self, rel: np.ndarray, dist: np.ndarray) -> np.ndarray:
        """(N, G): the world vectors ``rel`` (N, G, 3) from the drone inside the camera's FOV
        and range, the camera along body +x at the current yaw, level."""
        c, s = np.cos(self.yaw_rad)[:, None], np.sin(self.yaw_rad)[:, None]
        x = c * rel[..., 0] + s * rel[..., 1]
        y = -s * rel[..., 0] + c * rel[..., 1]
        return ((x > 0.0) & (np.abs(y) <= x * self._tan_h)
                & (np.abs(rel[..., 2]) <= x * self._tan_v) & (dist <= self._range_m))

    def _collisions(self, candidates: np.ndarray, off_centre: np.ndarray) -> np.ndarray:
        idx, t = self._arange, self.target
        code = np.zeros(self.n, dtype=np.int8)
        out = (self._dist_true_m[idx, t] > FOV_NEAR_FIELD_M) & ~self._in_view[idx, t]
        self.out_of_view_s = np.where(out, self.out_of_view_s + DT_S, 0.0)
        # The grace compares whole steps (a 1e-9 margin: 10 x 0.05 is not exactly 0.5).
        lost = candidates & out & (self.out_of_view_s > self.cfg.fov_grace_s + 1e-9)
        code[lost] = COLLISION_FOV
        code[candidates & off_centre] = COLLISION_PASSED_OFF_CENTRE
        pos = self.vehicle.pos_m
        outside = np.any((pos < self.courses.world_lo) | (pos > self.courses.world_hi), axis=1)
        code[candidates & outside] = COLLISION_WORLD_BOX
        return code

    def _sense(self, mask: np.ndarray, predict: bool) -> None:
        cfg = self.cfg
        rel = self.rel_true_m
        dist = np.sqrt((rel * rel).sum(axis=2))
        in_view = self.in_camera_view(rel, dist)
        self._dist_true_m, self._in_view = dist, in_view
        eps, u = self._noise.draw(mask, self.rngs)
        detected = in_view & (u >= cfg.detection_dropout) & mask[:, None]
        sigma = cfg.detection_noise_m + cfg.detection_noise_per_m * dist
        z = self.centres_m + sigma[..., None] * eps
        z[~detected] = math.nan
        if cfg.observation == "kf":
            self._track(z, dist, predict, mask)
        elif cfg.observation == "truth":
            self._predict_truth(mask, dist)
        else:
            self._raw.record(z, detected, self.t_s)
            rel_pos = self._raw.last_m - self.vehicle.pos_m[:, None, :]
            rel_vel = self._raw.gate_velocity_m_s() - self.vehicle.vel_m_s[:, None, :]
            self._fallback(rel_pos, rel_vel, self._raw.seen())
            self._store(mask, rel_pos, rel_vel)

    def _track(self, z: np.ndarray, dist: np.ndarray, predict: bool, mask: np.ndarray) -> None:
        n, g = self.n, self.n_gates
        if predict:
            self.tracker.predict(DT_S)
        self.tracker.update(z.reshape(n * g, 3), dist.reshape(n * g))
        pos = np.repeat(self.vehicle.pos_m, g, axis=0)
        vel = np.repeat(self.vehicle.vel_m_s, g, axis=0)
        rp, rv = self.tracker.relative_prediction(pos, vel, V_MAX_M_S)
        rel_pos, rel_vel = rp.reshape(n, g, 3), rv.reshape(n, g, 3)
        known = self.tracker.initialized.reshape(n, g).copy()
        if self.ekf is not None:
            use = (self.courses.swinging & (self.gates.amplitude_rad > 0.0)).reshape(n * g)
            R = self.courses.rotation.reshape(n * g, 3, 3)
            piv = self.courses.pivot_m.reshape(n * g, 3)
            zg = gateframe.to_gate(z.reshape(n * g, 3), piv, R)
            zg[~use] = math.nan
            if predict:
                self.ekf.predict(DT_S)
            self.ekf.update(zg, dist.reshape(n * g))
            erp, erv = self.ekf.relative_prediction(gateframe.to_gate(pos, piv, R),
                                                    gateframe.vector_to_gate(vel, R), V_MAX_M_S)
            erp = np.einsum("kij,kj->ki", R, erp).reshape(n, g, 3)
            erv = np.einsum("kij,kj->ki", R, erv).reshape(n, g, 3)
            u3 = use.reshape(n, g)
            rel_pos = np.where(u3[..., None], erp, rel_pos)
            rel_vel = np.where(u3[..., None], erv, rel_vel)
            known = np.where(u3, self.ekf.initialized.reshape(n, g), known)
        self._fallback(rel_pos, rel_vel, known)
        self._store(mask, rel_pos, rel_vel)

    def _fallback(self, rel_pos: np.ndarray, rel_vel: np.ndarray, known: np.ndarray) -> None:
        """Before a gate's first detection: its nominal centre, standing still."""
        if np.all(known):
            return
        miss = ~known
        rel_pos[miss] = (self.courses.nominal_m - self.vehicle.pos_m[:, None, :])[miss]
        rel_vel[miss] = np.broadcast_to(-self.vehicle.vel_m_s[:, None, :], rel_vel.shape)[miss]

    def _store(self, mask: np.ndarray, rel_pos: np.ndarray, rel_vel: np.ndarray) -> None:
        if mask.all():
            self.rel_pos_m, self.rel_vel_m_s = rel_pos, rel_vel
        else:
            self.rel_pos_m[mask] = rel_pos[mask]
            self.rel_vel_m_s[mask] = rel_vel[mask]

    def true_centres_m(
        self, t_s: np.ndarray, with_velocity: bool = True
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """True gate centres, velocities (N, G, 3) at per-gate times ``t_s`` (N, G) (the oracle)."""
        n, g = self.n, self.n_gates
        tt = np.asarray(t_s, dtype=np.float64).reshape(n * g)
        c = self._flat_gates.centres_m(tt).reshape(n, g, 3)
        v = self._flat_gates.velocities_m_s(tt).reshape(n, g, 3) if with_velocity else None
        return c, v

    def _predict_truth(self, mask: np.ndarray, dist: np.ndarray) -> None:
        c, v = self.true_centres_m(self.t_s[:, None] + time_to_reach_s(dist, V_MAX_M_S))
        assert v is not None
        self._store(mask, c - self.vehicle.pos_m[:, None, :], v - self.vehicle.vel_m_s[:, None, :])


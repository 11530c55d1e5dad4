"""The batched numpy core of the KFRL gate world: N independent copies stepped at once.

``GatesEnv`` (Gymnasium) is this core with N = 1, ``GatesVecEnv`` (SB3) is the same core with
N copies, so the two cannot drift apart: a copy's trajectory depends only on its own random
generator, never on N (tested for exact equality).

World rules (shared/spec/KFRL.md sections 1-3, with this project's choices):

* Reaching a gate: the drone-minus-gate vector, linearly interpolated over the step, comes within
  ``course.reach_radius_m`` of zero. For a static gate that is exactly "the segment the drone flew
  passes within the radius of the true centre"; for a swinging gate it also accounts for the
  gate's own motion during the step, so neither a fast drone nor a fast gate can skip through.
* Collision (-30, terminated): leaving the world box; crossing the target gate's plane (drone x >
  gate centre x) without reaching it ("passed_off_centre"); or the target's true centre leaving
  the camera's field of view ("fov"), checked only beyond ``FOV_NEAR_FIELD_M``.
* +30 on reaching the last gate; otherwise progress ``d_prev - d`` with ``d`` the distance to the
  target's *predicted* centre (the observation's own prediction); on the step where the target
  switches, ``d`` is measured to the gate just reached.
* 2D: the drone's z never changes and every gate's z is replaced by the drone's z, so the world is
  the x-y plane.

Randomness. Each copy owns one ``np.random.Generator``. At reset it draws, in this order, the gate
swing (``sitl.world.sample_gates``), the start (``sample_starts``) and the vehicle randomisation
(``VehicleBatch.reset``); ``sampling.EpisodeSampler`` draws exactly those numbers for all
resetting copies at once (one generator call per copy). Detection noise is drawn in blocks of
``sensing.NOISE_BLOCK_STEPS`` steps per copy (refilled when used up, discarded at reset), so a
step gathers its noise with one fancy index over all copies instead of N generator calls
(``sensing.NoiseBlocks``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import numpy as np

from onboard.contract import (
    DT_S,
    MAX_EPISODE_STEPS,
    V_MAX_M_S,
    Scenario,
    action_to_velocity_batch,
    observation_batch,
    time_to_reach_s,
)
from onboard.course import Course
from onboard.estimation import BatchedPendulumEKF, BatchedTracker, TrackerConfig
from sitl.world import GateMotions, Randomisation, VehicleBatch, sample_gates
from training.envs.sampling import EpisodeSampler
from training.envs.sensing import NoiseBlocks, RawDetections

logger = logging.getLogger(__name__)

#: The FOV rule is checked only farther than this from the target. Closer in, the gate legitimately
#: fills the image and its centre swings out of the frame while the drone flies through it (at
#: 0.5 m a 0.4 m lateral offset is already 39 deg off axis): that is the approach, not a failure.
FOV_NEAR_FIELD_M = 1.0
COLLISION_REWARD = -30.0
SUCCESS_REWARD = 30.0

OBSERVATIONS = ("kf", "truth", "raw")
DYNAMICS = ("kinematic", "px4")
#: ``tracker_kind`` values: the CV ``BatchedTracker`` or the pendulum ``BatchedPendulumEKF``.
TRACKER_KINDS = ("cv", "pendulum_ekf")

CONTRACTS = ("v1", "v2")
COURSE_SEEDS = ("train", "heldout")
#: The v2 FOV rule's grace (docs/training.md, "Any course"): after a pass the next gate can be
#: off the camera axis until the yaw rule has turned; v1 has no grace.
V2_FOV_GRACE_S = 0.5

#: info["collision"] values by code (code 0 = no collision).
COLLISION_NAMES = (None, "world_box", "fov", "passed_off_centre")
COLLISION_NONE, COLLISION_WORLD_BOX, COLLISION_FOV, COLLISION_PASSED_OFF_CENTRE = 0, 1, 2, 3


@dataclass(frozen=True)
class EnvConfig:
    """Everything that defines one world variant (the env keyword options, resolved)."""

    scenario: Scenario
    course: Course
    observation: str = "kf"  # "kf" tracker prediction, "truth" true prediction, "raw" detections
    dynamics: str = "px4"  # sitl.world.VehicleBatch dynamics
    randomise: bool = True  # per-episode vehicle Randomisation (px4 dynamics only)
    detection_noise_m: float = 0.03
    detection_noise_per_m: float = 0.01
    detection_dropout: float = 0.05
    omega_rad_s: float | None = None  # fixes every gate's swing speed (sweeps)
    # Training on faster swings than the course's: every gate's ω is drawn from this [lo, hi]
    # instead of the course's range (``course`` then holds the widened copy, so the reset's
    # sampling draws from it with the same random numbers). ``omega_rad_s`` still wins.
    omega_range_rad_s: tuple[float, float] | None = None
    max_episode_steps: int = MAX_EPISODE_STEPS
    tracker: TrackerConfig | None = None  # None: CV defaults with the detection noise above
    # "pendulum_ekf" runs the pendulum EKF (course pivots known) for 3D swinging gates; static
    # gates and 2D worlds always use the CV tracker (see ``uses_pendulum_ekf``).
    tracker_kind: str = "cv"
    # Contract v2 (issue 12, ``training.envs.core_v2``): "v1" is the thesis' world, above.
    contract: str = "v1"
    random_courses: bool = False  # v2: a new random course per episode (``course`` the template)
    course_seeds: str = "train"  # v2 random courses: "train" or "heldout" seeds
    fov_grace_s: float = V2_FOV_GRACE_S  # v2: how long the target may be out of view in a row
    yaw_control: str = "rule"  # v2: "rule" (the contract's), "action" (a 4th action: yaw rate)

    def __post_init__(self) -> None:
        if self.contract not in CONTRACTS:
            raise ValueError(f"contract: must be one of {CONTRACTS}, got {self.contract!r}")
        if self.course_seeds not in COURSE_SEEDS:
            raise ValueError(f"course_seeds: must be one of {COURSE_SEEDS}, "
                             f"got {self.course_seeds!r}")
        if self.random_courses and self.contract != "v2":
            raise ValueError("random_courses: needs contract v2")
        if not (math.isfinite(self.fov_grace_s) and 0.0 <= self.fov_grace_s <= 5.0):
            raise ValueError(f"fov_grace_s: must be in [0, 5], got {self.fov_grace_s}")
        if self.tracker_kind not in TRACKER_KINDS:
            raise ValueError(f"tracker_kind: must be one of {TRACKER_KINDS}, "
                             f"got {self.tracker_kind!r}")
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"observation: must be one of {OBSERVATIONS}, got {self.observation!r}")
        if self.dynamics not in DYNAMICS:
            raise ValueError(f"dynamics: must be one of {DYNAMICS}, got {self.dynamics!r}")
        if not (math.isfinite(self.detection_noise_m) and 0.0 <= self.detection_noise_m <= 5.0):
            raise ValueError(f"detection_noise_m: must be in [0, 5], got {self.detection_noise_m}")
        if not (
            math.isfinite(self.detection_noise_per_m) and 0.0 <= self.detection_noise_per_m <= 1.0
        ):
            raise ValueError(
                f"detection_noise_per_m: must be in [0, 1], got {self.detection_noise_per_m}"
            )
        if not 0.0 <= self.detection_dropout < 1.0:
            raise ValueError(f"detection_dropout: must be in [0, 1), got {self.detection_dropout}")
        if self.omega_rad_s is not None and not (
            math.isfinite(self.omega_rad_s) and 0.0 <= self.omega_rad_s <= 10.0
        ):
            raise ValueError(f"omega_rad_s: must be None or in [0, 10], got {self.omega_rad_s}")
        if self.omega_range_rad_s is not None:
            object.__setattr__(self, "omega_range_rad_s", _check_omega_range(self.omega_range_rad_s))
            object.__setattr__(self, "course", _with_omega_range(self.course,
                                                                 self.omega_range_rad_s))
        if self.tracker is not None and self.tracker.dims != self.scenario.n_dims:
            raise ValueError(
                f"tracker.dims: must be {self.scenario.n_dims} for a {self.scenario.dims} "
                f"scenario, got {self.tracker.dims}"
            )
        if not 1 <= self.max_episode_steps <= 1_000_000:
            raise ValueError(
                f"max_episode_steps: must be in [1, 1000000], got {self.max_episode_steps}"
            )


def _check_omega_range(value: object) -> tuple[float, float]:
    """``[lo, hi]`` (a list from config.json or a tuple) with 0 <= lo <= hi <= 10 rad/s."""
    try:
        lo, hi = (float(v) for v in value)  # type: ignore[attr-defined]
    except (TypeError, ValueError):
        raise ValueError(f"omega_range_rad_s: must be None or [lo, hi], got {value!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo <= hi <= 10.0):
        raise ValueError(f"omega_range_rad_s: must satisfy 0 <= lo <= hi <= 10, got {value!r}")
    return (lo, hi)


def _with_omega_range(course: Course, omega_range_rad_s: tuple[float, float]) -> Course:
    """``course`` with every gate's ω range replaced (what the gates are sampled from)."""
    gates = tuple(replace(g, omega_rad_s=omega_range_rad_s) for g in course.gates)
    return replace(course, gates=gates)


def uses_pendulum_ekf(cfg: EnvConfig) -> bool:
    """Whether the env's "kf" observation runs the pendulum EKF: asked for, and the gates swing
    in 3D. A static gate has no swing to identify, and a 2D world has no z to measure the swing
    in (the EKF measures y-z), so those always use the CV tracker."""
    sc = cfg.scenario
    return cfg.tracker_kind == "pendulum_ekf" and sc.gates == "dynamic" and sc.dims == "3d"


def tracker_config(cfg: EnvConfig) -> TrackerConfig:
    """The tracker the env runs (what an export should record): the given one, or the CV
    defaults with the env's own detection noise (a zero noise floor is raised to 1 mm so the
    filter's R stays positive)."""
    if cfg.tracker is not None:
        return cfg.tracker
    return TrackerConfig(
        dims=cfg.scenario.n_dims,
        meas_noise_m=max(cfg.detection_noise_m, 1e-3),
        meas_noise_per_m=cfg.detection_noise_per_m,
    )


@dataclass
class StepResult:
    """One batched step; arrays of length N. ``obs`` is the post-step observation (before any
    auto-reset, which the vector env does)."""

    obs: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray  # the step count reached max_episode_steps (not terminated)


class GatesCore:
    """N copies of the gate world (see the module docstring). Arrays lead with N."""

    def __init__(self, n: int, cfg: EnvConfig) -> None:
        if n < 1:
            raise ValueError(f"n: must be >= 1, got {n}")
        self.n = n
        self.cfg = cfg
        sc = cfg.scenario
        course = cfg.course
        self.scenario = sc
        self.is_2d = sc.dims == "2d"
        self.n_gates = g = len(course.gates)
        self.vehicle = VehicleBatch(n, DT_S, cfg.dynamics,
                                    randomisation=Randomisation() if cfg.randomise else None)
        self.rngs: list[np.random.Generator] = [np.random.default_rng() for _ in range(n)]
        self.gates: GateMotions = sample_gates(course, np.random.default_rng(0), n, dynamic=False)
        self._flat_gates = _one_gate_per_row(self.gates)
        self.t_s = np.zeros(n)
        self.steps = np.zeros(n, dtype=np.int64)
        self.target = np.zeros(n, dtype=np.int64)
        self.gates_passed = np.zeros(n, dtype=np.int64)
        self.success = np.zeros(n, dtype=bool)
        self.collision = np.zeros(n, dtype=np.int8)
        self.miss_m = np.full((n, g), math.nan)
        self.d_prev_m = np.zeros(n)
        self.centres_m = np.zeros((n, g, 3))  # true gate centres now (2D: z = drone z)
        self.rel_true_m = np.zeros((n, g, 3))  # true centre minus drone, now
        self.rel_pos_m = np.zeros((n, g, 3))  # the observation's predicted relative positions
        self.rel_vel_m_s = np.zeros((n, g, 3))
        self._dist_true_m = np.zeros((n, g))  # |rel_true_m|, from the last frame
        self._in_view = np.zeros((n, g), dtype=bool)  # true centre inside the FOV and range
        self._noise = NoiseBlocks(n, g)
        self._arange = np.arange(n)
        self.tracker: BatchedTracker | BatchedPendulumEKF
        if uses_pendulum_ekf(cfg):
            # The pivots are the course's (sample_gates never moves them), one row per gate copy.
            pivots = np.tile(np.array([gt.pivot_m for gt in course.gates], dtype=np.float64), (n, 1))
            self.tracker = BatchedPendulumEKF(pivots, tracker_config(cfg))
        else:
            self.tracker = BatchedTracker(n * g, tracker_config(cfg))
        self._raw = RawDetections(n, g)  # what the "raw" observation reads
        # Truth-free fallback before a gate's first detection: its nominal (static) centre.
        mid_rod = np.array([sum(gt.rod_length_m) / 2 for gt in course.gates])
        self.nominal_m = np.array([gt.pivot_m for gt in course.gates], dtype=np.float64)
        self.nominal_m[:, 2] -= mid_rod
        self._world_lo = np.array(course.world.min_m)
        self._world_hi = np.array(course.world.max_m)
        self._tan_h = course.camera.tan_half_fov_h
        self._tan_v = course.camera.tan_half_fov_v
        self._range_m = course.camera.range_m
        self._reach_m = course.reach_radius_m
        self._sampler = EpisodeSampler(course, sc, cfg.omega_rad_s, cfg.randomise)

    # ------------------------------------------------------------------------------------------
    # Public state

    @property
    def pos_m(self) -> np.ndarray:
        return self.vehicle.pos_m

    @property
    def vel_m_s(self) -> np.ndarray:
        return self.vehicle.vel_m_s

    def true_centres_m(
        self, t_s: np.ndarray, with_velocity: bool = True
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """True gate centres and velocities (N, G, 3) at per-gate times ``t_s`` (N, G); 2D: z is
        the drone's z (and the z velocity 0)."""
        n, g = self.n, self.n_gates
        flat = self._flat_gates
        tt = np.asarray(t_s, dtype=np.float64).reshape(n * g)
        c = flat.centres_m(tt).reshape(n, g, 3)
        v = flat.velocities_m_s(tt).reshape(n, g, 3) if with_velocity else None
        if self.is_2d:
            c[..., 2] = self.vehicle.pos_m[:, None, 2]
            if v is not None:
                v[..., 2] = 0.0
        return c, v

    def observation(self) -> np.ndarray:
        """The contract observation (N, obs_dim) of the current target."""
        idx = self._arange
        return observation_batch(
            self.scenario,
            self.rel_pos_m[idx, self.target],
            self.rel_vel_m_s[idx, self.target],
        )

    # ------------------------------------------------------------------------------------------
    # Reset and step

    def reset(self, mask: np.ndarray) -> np.ndarray:
        """Start new episodes where ``mask`` is true, each from its own generator in ``rngs``.
        Returns the observations of all N copies."""
        mask = np.asarray(mask, dtype=bool)
        rows = np.flatnonzero(mask)
        if rows.size:
            self._draw_episodes(mask, rows)
        self._noise.discard(mask)
        self.t_s[mask] = 0.0
        self.steps[mask] = 0
        self.target[mask] = 0
        self.gates_passed[mask] = 0
        self.success[mask] = False
        self.collision[mask] = COLLISION_NONE
        self.miss_m[mask] = math.nan
        self.tracker.reset(np.repeat(mask, self.n_gates))
        self._raw.reset(mask)
        self._refresh_truth(mask)
        # The first frame: the gate is in view at the start, so the track starts right away.
        self._sense(mask, predict=False)
        self.d_prev_m[mask] = np.linalg.norm(self.rel_pos_m[mask, 0], axis=1)
        return self.observation()

    def _draw_episodes(self, mask: np.ndarray, rows: np.ndarray) -> None:
        """Gates, start and vehicle of the new episodes in ``rows`` (``mask``), all at once, each
        from its own generator (``sampling.EpisodeSampler``)."""
        gm, start, vehicle_rng = self._sampler.draw([self.rngs[i] for i in rows])
        self.gates.assign(mask, gm)
        self.vehicle.reset(mask, start, vehicle_rng)  # type: ignore[arg-type]

    def step(self, actions: np.ndarray) -> StepResult:
        """Advance every copy by ``DT_S`` with contract actions (N, act_dim) or (N,) discrete."""
        n, idx = self.n, self._arange
        cmd = action_to_velocity_batch(self.scenario, actions, V_MAX_M_S)
        rel_before = self.rel_true_m[idx, self.target]
        self.vehicle.step(cmd)
        self.t_s += DT_S
        self.steps += 1
        everyone = np.ones(n, dtype=bool)
        self._refresh_truth(everyone)
        self._sense(everyone, predict=True)

        target = self.target
        last = self.n_gates - 1
        rel_after = self.rel_true_m[idx, target]
        miss = _segment_origin_distance(rel_before, rel_after)
        reached = miss <= self._reach_m
        d_all = np.sqrt((self.rel_pos_m * self.rel_pos_m).sum(axis=2))
        d_old_target = d_all[idx, target]
        reward = self.d_prev_m - d_old_target

        self.miss_m[reached, target[reached]] = miss[reached]
        self.gates_passed += reached
        won = reached & (target == last)
        advance = reached & ~won
        self.target = target + advance
        self.success |= won

        collision = self._collisions(~reached)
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

    def _refresh_truth(self, mask: np.ndarray) -> None:
        c = self.gates.centres_m(self.t_s)
        if self.is_2d:
            c[..., 2] = self.vehicle.pos_m[:, None, 2]
        rel = c - self.vehicle.pos_m[:, None, :]
        if mask.all():  # the step: no fancy indexing needed
            self.centres_m, self.rel_true_m = c, rel
        else:
            self.centres_m[mask] = c[mask]
            self.rel_true_m[mask] = rel[mask]

    def _in_fov(self, rel: np.ndarray, dist: np.ndarray) -> np.ndarray:
        x = rel[..., 0]
        return (
            (x > 0.0)
            & (np.abs(rel[..., 1]) <= x * self._tan_h)
            & (np.abs(rel[..., 2]) <= x * self._tan_v)
            & (dist <= self._range_m)
        )

    def _collisions(self, candidates: np.ndarray) -> np.ndarray:
        """Collision codes (N,) for the copies in ``candidates`` (those that did not reach)."""
        idx = self._arange
        pos = self.vehicle.pos_m
        code = np.zeros(self.n, dtype=np.int8)
        target = self.target
        rel_x = self.rel_true_m[idx, target, 0]
        dist = self._dist_true_m[idx, target]
        lost = candidates & (dist > FOV_NEAR_FIELD_M) & ~self._in_view[idx, target]
        code[lost] = COLLISION_FOV
        code[candidates & (rel_x < 0.0)] = COLLISION_PASSED_OFF_CENTRE
        outside = np.any((pos < self._world_lo) | (pos > self._world_hi), axis=1)
        code[candidates & outside] = COLLISION_WORLD_BOX
        return code

    def _sense(self, mask: np.ndarray, predict: bool) -> None:
        """Simulated detections for the copies in ``mask``, the tracker, and the predictions."""
        cfg = self.cfg
        n, g = self.n, self.n_gates
        rel = self.rel_true_m
        dist = np.sqrt((rel * rel).sum(axis=2))
        in_view = self._in_fov(rel, dist)
        self._dist_true_m, self._in_view = dist, in_view
        eps, u = self._noise.draw(mask, self.rngs)
        detected = in_view & (u >= cfg.detection_dropout) & mask[:, None]
        sigma = cfg.detection_noise_m + cfg.detection_noise_per_m * dist
        z = self.centres_m + sigma[..., None] * eps
        if self.is_2d:
            z[..., 2] = self.vehicle.pos_m[:, None, 2]
        z[~detected] = math.nan
        if cfg.observation == "kf":
            if predict:
                self.tracker.predict(DT_S)
            self.tracker.update(z.reshape(n * g, 3), dist.reshape(n * g))
            self._predict_kf(mask)
        elif cfg.observation == "truth":
            self._predict_truth(mask, dist)
        else:
            self._predict_raw(mask, z, detected)

    def _fallback(self, rel_pos: np.ndarray, rel_vel: np.ndarray, known: np.ndarray) -> None:
        """Truth-free fallback where no detection was ever made: the course's nominal centre,
        standing still."""
        if np.all(known):
            return
        pos = self.vehicle.pos_m
        nominal = np.broadcast_to(self.nominal_m, rel_pos.shape).copy()
        if self.is_2d:
            nominal[..., 2] = pos[:, None, 2]
        miss = ~known
        rel_pos[miss] = (nominal - pos[:, None, :])[miss]
        rel_vel[miss] = np.broadcast_to(-self.vehicle.vel_m_s[:, None, :], rel_vel.shape)[miss]

    def _store(self, mask: np.ndarray, rel_pos: np.ndarray, rel_vel: np.ndarray) -> None:
        if self.is_2d:
            rel_pos[..., 2] = 0.0
            rel_vel[..., 2] = 0.0
        if mask.all():
            self.rel_pos_m, self.rel_vel_m_s = rel_pos, rel_vel
        else:
            self.rel_pos_m[mask] = rel_pos[mask]
            self.rel_vel_m_s[mask] = rel_vel[mask]

    def _predict_kf(self, mask: np.ndarray) -> None:
        n, g = self.n, self.n_gates
        pos = np.repeat(self.vehicle.pos_m, g, axis=0)
        vel = np.repeat(self.vehicle.vel_m_s, g, axis=0)
        rp, rv = self.tracker.relative_prediction(pos, vel, V_MAX_M_S)
        rel_pos, rel_vel = rp.reshape(n, g, 3), rv.reshape(n, g, 3)
        self._fallback(rel_pos, rel_vel, self.tracker.initialized.reshape(n, g))
        self._store(mask, rel_pos, rel_vel)

    def _predict_truth(self, mask: np.ndarray, dist: np.ndarray) -> None:
        tau = time_to_reach_s(dist, V_MAX_M_S)
        c, v = self.true_centres_m(self.t_s[:, None] + tau)
        rel_pos = c - self.vehicle.pos_m[:, None, :]
        rel_vel = v - self.vehicle.vel_m_s[:, None, :]
        self._store(mask, rel_pos, rel_vel)

    def _predict_raw(self, mask: np.ndarray, z: np.ndarray, detected: np.ndarray) -> None:
        """No prediction: the latest raw detection relative to the drone now, and a velocity by
        finite difference of the last two detections (zero until there are two)."""
        raw = self._raw
        raw.record(z, detected, self.t_s)
        rel_pos = raw.last_m - self.vehicle.pos_m[:, None, :]
        rel_vel = raw.gate_velocity_m_s() - self.vehicle.vel_m_s[:, None, :]
        self._fallback(rel_pos, rel_vel, raw.seen())
        self._store(mask, rel_pos, rel_vel)


def _one_gate_per_row(gm: GateMotions) -> GateMotions:
    """(N, G) gates as (N * G, 1), as views: ``GateMotions.assign`` writes in place, so the rows
    stay current."""
    m = gm.rod_length_m.size
    return GateMotions(
        gm.pivot_m.reshape(m, 1, 3),
        gm.rod_length_m.reshape(m, 1),
        gm.amplitude_rad.reshape(m, 1),
        gm.omega_rad_s.reshape(m, 1),
        gm.phase_rad.reshape(m, 1),
        gm.heading_rad.reshape(m, 1),
        gm.tilt_rad.reshape(m, 1),
    )


def _segment_origin_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (N,) from the origin to the segments a -> b (N, 3)."""
    d = b - a
    dd = (d * d).sum(axis=1)
    s = np.clip(-(a * d).sum(axis=1) / np.where(dd > 0.0, dd, 1.0), 0.0, 1.0)
    p = a + s[:, None] * d
    return np.sqrt((p * p).sum(axis=1))

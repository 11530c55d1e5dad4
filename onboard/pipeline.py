"""The per-tick control pipeline, pure: measurements + vehicle state in, a safe setpoint out.

No I/O, no clock, no asyncio: the daemon hands each tick its time (from its one injected
monotonic clock), the vehicle state and the gate measurements that arrived since the last tick,
and gets a :class:`TickOutput`. Because it is pure, ``kfrl-onboard replay`` feeds the logged
inputs back and must reproduce the logged setpoints bit for bit.

Stages per tick:

1. trackers, one per gate, the kind the policy was trained with (``onboard.estimation``, on
   filterpy): the CV Kalman filter or the pendulum EKF. Predict to each measurement's capture
   time, fuse it, predict to the tick time. A measurement older than the trackers' clock (it
   arrived late) is fused at the trackers' current time rather than dropped.
2. target selection, mirroring the training envs ("target = first gate not yet reached"). Onboard
   we only know estimates, so gate k counts as reached when the *estimated* centre is within
   ``course.reach_radius_m`` of the drone, or the drone has crossed the gate's x plane
   (``drone_x >= gate.x_m``; gates swing in the y-z plane so their x is fixed).
3. observation via ``onboard.contract.observation`` from the target tracker's
   ``relative_prediction(drone_pos, drone_vel, V_MAX_M_S)`` (its centre at t + tau, tau the
   time to reach it). A target that has never been seen
   uses the course's nominal centre (pivot + mid rod length, upright) with zero velocity, and
   its "detection age" counts from the moment it became the target.
4. policy (anything with ``act(obs)``, normally ``OnnxPolicy``) -> velocity via
   ``contract.action_to_velocity`` -> :class:`onboard.safety.Safety`.
5. after the last gate, the last command is kept for ``fly_through_s`` (still through the
   safety layer), then ``done``: the switch can come up to ``reach_radius_m`` before the plane.

Caches. After 50 ms of sleep the tick's code and data are cold and the same tick costs several
times a hot one; :meth:`Pipeline.warm`, a shadow tick on copied state ~1.5 ms before the
deadline, brings it back (docs/onboard.md, "Estimation", has the measured costs).

Also here: :class:`PoseHistory`, the short ring of telemetry poses stamped on arrival, from which
the daemon interpolates the vehicle pose at a camera frame's capture time.
"""

from __future__ import annotations

import bisect
import copy
import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from onboard import contract
from onboard.contract import ContractError, Scenario
from onboard.course import Course
from onboard.estimation import CODE_NAMES, PendulumEKFConfig, Tracker, TrackerConfig, make_tracker
from onboard.safety import Safety


class Policy(Protocol):
    def act(self, obs: np.ndarray) -> np.ndarray | int: ...


@dataclass(frozen=True)
class Measurement:
    """One gate seen in one frame, already in the world (NED course) frame."""

    gate_index: int
    capture_s: float  # daemon monotonic clock
    z_world_m: tuple[float, float, float]
    range_m: float

    def as_list(self) -> list[Any]:
        return [self.gate_index, self.capture_s, list(self.z_world_m), self.range_m]

    @classmethod
    def from_list(cls, v: list[Any]) -> Measurement:
        z = v[2]
        return cls(int(v[0]), float(v[1]), (float(z[0]), float(z[1]), float(z[2])), float(v[3]))


@dataclass
class TickOutput:
    velocity_m_s: tuple[float, float, float]
    hold: bool
    reason: str
    coasting: bool
    target: int  # index of the target gate; == n_gates when every gate is passed
    done: bool  # every gate passed
    passed: list[int]  # gates passed at this tick
    obs: list[float] | None
    action: list[float] | None
    detection_age_s: float
    codes: list[str]  # tracker update result per measurement
    gate_est_m: list[list[float]]  # tracker position per gate (NaN rows: never seen)
    latency_us: dict[str, float] = field(default_factory=dict)
    yaw_deg: float = 0.0  # the yaw setpoint sent with the velocity (contract v1: always 0)
    crossings: list[list[Any]] = field(default_factory=list)  # v2: [gate, outcome, miss_m]


def _floats3(x: Any, name: str) -> list[float]:
    """A 3-vector as plain floats (``np.asarray(x, float64).reshape(3)``'s values, without
    numpy's per-call overhead for the daemon's (3,) arrays)."""
    if isinstance(x, np.ndarray) and x.shape == (3,):
        return [float(v) for v in x.tolist()]
    a = np.asarray(x, dtype=np.float64)
    if a.size != 3:
        raise ValueError(f"{name}: expected 3 values, got shape {a.shape}")
    return [float(v) for v in a.reshape(3).tolist()]


@dataclass
class _TrackerWork:
    """One tick's tracker work (``Pipeline._plan``): per step, the time to predict by and the
    detections to fuse after it (gate -> (z, range, indices of its measurements' codes)); the
    gates whose trackers have not had it yet; the output lists it fills in."""

    codes: list[str]
    todo: set[int]
    steps: list[tuple[float, dict[int, tuple[list[float], float, list[int]]]]] = field(
        default_factory=list)
    gate_est: list[list[float]] = field(default_factory=list)


@dataclass(frozen=True)
class TrackerChoice:
    """The estimator a policy flies with: what it was trained with (the model's metadata)."""

    kind: str
    cfg: TrackerConfig
    ekf_cfg: PendulumEKFConfig | None


def tracker_for_policy(policy: Any, scenario: Scenario, course: Course) -> TrackerChoice:
    """Rebuild the training env's tracker from a policy's ``tracker_kind`` /
    ``tracker_settings`` / ``ekf_settings`` (``OnnxPolicy``); models without them get the CV
    defaults with the course's detection noise, which is what those were trained with. The
    safety layer, not the tracker, owns detection-age decisions, hence ``max_coast_s``."""
    settings = dict(getattr(policy, "tracker_settings", None) or {})
    settings.setdefault("meas_noise_m", max(course.detection_noise_m, 1e-3))
    settings.setdefault("meas_noise_per_m", course.detection_noise_per_m)
    settings.update(dims=scenario.n_dims, max_coast_s=1e4)
    known = set(TrackerConfig.__dataclass_fields__)
    cfg = TrackerConfig(**{k: v for k, v in settings.items() if k in known})
    kind = getattr(policy, "tracker_kind", "cv") or "cv"
    ekf = getattr(policy, "ekf_settings", None) or {}
    ekf_known = set(PendulumEKFConfig.__dataclass_fields__)
    ekf_cfg = (PendulumEKFConfig(**{k: v for k, v in ekf.items() if k in ekf_known})
               if kind == "pendulum_ekf" else None)
    return TrackerChoice(kind, cfg, ekf_cfg)


def default_tracker_config(course: Course, scenario: Scenario) -> TrackerConfig:
    """The trackers' settings when the model names none: the course's detection noise."""
    return TrackerConfig(
        dims=scenario.n_dims,
        meas_noise_m=max(course.detection_noise_m, 1e-3),
        meas_noise_per_m=course.detection_noise_per_m,
        max_coast_s=1e4,  # the safety layer owns detection-age decisions
    )


class Pipeline:
    """One control tick: the gate trackers (one :class:`onboard.estimation.Tracker` per gate),
    the target, the contract's observation, the policy and the safety layer."""

    def __init__(
        self,
        course: Course,
        scenario: Scenario,
        policy: Policy,
        safety: Safety,
        tracker_cfg: TrackerConfig | None = None,
        v_max_m_s: float = contract.V_MAX_M_S,
        fly_through_s: float = 0.0,
        tracker_kind: str = "cv",
        ekf_cfg: PendulumEKFConfig | None = None,
    ) -> None:
        """``tracker_kind`` is the estimator the policy was trained with (``OnnxPolicy.
        tracker_kind``): "cv", or "pendulum_ekf" (3D dynamic gates only, pivots from the
        course), as the training env chooses."""
        self.course = course
        self.scenario = scenario
        self.policy = policy
        self.safety = safety
        self.v_max_m_s = v_max_m_s
        self.fly_through_s = fly_through_s
        self._last_command: tuple[float, float, float] | None = None
        self._done_since_s: float | None = None
        self.n_gates = len(course.gates)
        self.tracker_cfg = tracker_cfg or default_tracker_config(course, scenario)
        if tracker_kind == "pendulum_ekf" and (scenario.dims != "3d" or scenario.gates != "dynamic"):
            raise ValueError(
                f"tracker_kind: pendulum_ekf needs a 3D dynamic-gate scenario, got {scenario.name}"
            )
        self.trackers: list[Tracker] = [
            make_tracker(tracker_kind, self.tracker_cfg, g.pivot_m, ekf_cfg) for g in course.gates
        ]
        self.tracker_kind = tracker_kind
        self.gate_x_m = [float(g.x_m) for g in course.gates]
        self._nominal = [course.nominal_centre_m(k) for k in range(self.n_gates)]
        self.target = 0
        self.target_since_s: float | None = None
        self.tracker_time_s: float | None = None
        self._nan_est = [math.nan] * self.tracker_cfg.dims
        self._last_pose: tuple[list[float], list[float], float] | None = None  # for warm()
        self._last_meas: list[Measurement] = []  # for warm()
        self._work: _TrackerWork | None = None  # a deferred tick's tracker work (settle())
        self._yaw_meas_rad = 0.0  # this tick's vehicle yaw (tick's drone_yaw_rad)

    # -- trackers -----------------------------------------------------------------------------
    def _advance(self, t_s: float) -> float:
        """Move the trackers' clock to ``t_s`` (never back): the time step to predict by."""
        if self.tracker_time_s is None:
            self.tracker_time_s = t_s
            return 0.0
        dt = t_s - self.tracker_time_s
        if dt <= 0.0:
            return 0.0
        self.tracker_time_s = t_s
        return dt

    def _plan(self, measurements: list[Measurement], t_s: float) -> _TrackerWork:
        """This tick's tracker work, planned but not done: measurements in capture order, one
        frame (same capture time) at a time, each gate taking the frame's last measurement of it
        and every measurement getting its gate's code; predict to each frame's capture time, then
        to ``t_s``. A measurement older than the trackers' clock is fused at the current time."""
        work = _TrackerWork(codes=[], todo=set(range(self.n_gates)))
        frames: dict[float, list[Measurement]] = {}
        for m in sorted(measurements, key=lambda m: m.capture_s):
            if not 0 <= m.gate_index < self.n_gates:
                work.codes.append("bad_index")
                continue
            frames.setdefault(m.capture_s, []).append(m)
        d = self.tracker_cfg.dims
        rows: list[tuple[float, dict[int, tuple[list[float], float, list[int]]]]] = []
        for capture_s, ms in frames.items():
            row: dict[int, tuple[list[float], float, list[int]]] = {}
            for m in ms:
                rng = float(m.range_m)
                slots = row[m.gate_index][2] if m.gate_index in row else []
                slots.append(len(work.codes))
                work.codes.append("")
                row[m.gate_index] = ([float(x) for x in m.z_world_m],
                                     rng if math.isfinite(rng) else math.inf, slots)
            # A negative range refuses the tick before any filter or clock changes, as the
            # batched update refuses its frame.
            for z, rng, _ in row.values():
                if rng < 0.0 and all(math.isfinite(x) for x in z[:d]):
                    raise ValueError("range_m: must be >= 0 where a detection is given")
            rows.append((capture_s, row))
        work.steps = [(self._advance(capture_s), row) for capture_s, row in rows]
        work.steps.append((self._advance(t_s), {}))
        return work

    def _bring(self, k: int) -> None:
        """Do gate ``k``'s share of the planned work: every tracker gets the same predicts, and
        its own gate's detections, so the order in which the trackers are brought up to date
        changes no number."""
        work = self._work
        if work is None or k not in work.todo:
            return
        tr = self.trackers[k]
        for dt, row in work.steps:
            if dt > 0.0:
                tr.predict(dt)
            got = row.get(k)
            if got is not None:
                code = CODE_NAMES[tr.update(got[0], got[1])]
                for i in got[2]:
                    work.codes[i] = code
        work.todo.discard(k)

    def settle(self) -> None:
        """Finish the tracker work a ``tick(defer=True)`` left: the gates that were not needed
        for its setpoint. The daemon calls it after the send; the next tick calls it anyway."""
        work = self._work
        if work is None:
            return
        work.gate_est[:] = self.gate_estimates()  # in place: the tick's output holds the list
        self._work = None

    def has_track(self, gate_index: int = 0) -> bool:
        self._bring(gate_index)
        return self.trackers[gate_index].initialized

    # -- target -------------------------------------------------------------------------------
    def _near(self, k: int, pos: list[float]) -> bool:
        self._bring(k)
        tr = self.trackers[k]
        if not tr.initialized:
            return False
        d = self.scenario.n_dims
        p = tr.position_m.tolist()
        r = self.course.reach_radius_m
        return sum((p[i] - pos[i]) ** 2 for i in range(d)) <= r * r

    def _passed(self, k: int, pos: list[float]) -> bool:
        """Gate ``k`` is behind the vehicle: v1's plane x = gate x (contract v2 overrides)."""
        return pos[0] >= self.gate_x_m[k]

    def _select_target(self, t_s: float, pos: list[float]) -> list[int]:
        passed = []
        while self.target < self.n_gates:
            k = self.target
            if not (self._passed(k, pos) or self._near(k, pos)):
                break
            passed.append(k)
            self.target += 1
            self.target_since_s = t_s
        if self.target_since_s is None:
            self.target_since_s = t_s
        return passed

    def _relative(self, pos: list[float], vel: list[float]
                  ) -> tuple[list[float], list[float], float]:
        """The target's ``relative_prediction`` and detection age; a target never seen gives
        the course's nominal centre, zero velocity and an infinite age."""
        k = self.target
        self._bring(k)
        tr = self.trackers[k]
        if tr.initialized:
            rel_pos, rel_vel = tr.relative_prediction(pos, vel, self.v_max_m_s)
            return rel_pos.tolist(), rel_vel.tolist(), tr.time_since_update_s
        c = self._nominal[k]
        rel = [c[0] - pos[0], c[1] - pos[1], c[2] - pos[2]]
        if self.scenario.n_dims == 2:
            rel[2] = 0.0
        return rel, [-vel[0], -vel[1], -vel[2]], math.inf

    def gate_estimates(self) -> list[list[float]]:
        """Tracker position per gate (``dims`` values; NaN rows: never seen)."""
        for k in range(self.n_gates):
            self._bring(k)
        return [tr.position_m.tolist() if tr.initialized else list(self._nan_est)
                for tr in self.trackers]

    def warm(self, t_s: float) -> None:
        """A shadow tick at ``t_s`` (the coming deadline) on copies of the state: nothing of this
        pipeline changes (trackers, target, safety counters, last command), but the tick's code,
        the policy's weights and ONNX Runtime's working set are back in the caches that 50 ms of
        sleep and the other core's work evicted. The shadow fuses the last tick's measurements
        again, so the filters' update path is warmed too, not only their predict. Call it ~1-2 ms
        before the tick; it costs about one hot tick of CPU. Needs a policy whose ``act`` has no
        side effects (``OnnxPolicy``). Does nothing before the first tick."""
        if self._last_pose is None:
            return
        self.settle()
        shadow = copy.copy(self)
        shadow.trackers = [tr.copy() for tr in self.trackers]
        shadow.safety = copy.copy(self.safety)
        shadow._last_pose = None
        pos, vel, yaw = self._last_pose
        shadow.tick(t_s, pos, vel, self._last_meas, drone_yaw_rad=yaw)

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
        defer: bool = False,
        drone_yaw_rad: float = 0.0,
    ) -> TickOutput:
        """One tick; ``drone_yaw_rad`` is the vehicle's yaw (only contract v2's yaw rule reads
        it). With ``defer`` only the trackers the setpoint needs (the target, and the
        gates checked for a switch) are brought up to date before it is computed; the rest
        waits for :meth:`settle`, and until then the output's ``codes`` and ``gate_est_m`` are
        incomplete. The numbers are the same either way (a test holds them equal)."""
        self.settle()
        self._yaw_meas_rad = float(drone_yaw_rad)
        out = self._tick(t_s, drone_pos_m, drone_vel_m_s, measurements)
        if not defer:
            self.settle()
        return out

    def _tick(self, t_s: float, drone_pos_m: np.ndarray, drone_vel_m_s: np.ndarray,
              measurements: list[Measurement]) -> TickOutput:
        t0 = time.perf_counter_ns()
        pos = _floats3(drone_pos_m, "drone_pos_m")
        vel = _floats3(drone_vel_m_s, "drone_vel_m_s")
        self._last_pose = (pos, vel, self._yaw_meas_rad)
        self._last_meas = list(measurements)
        self._work = work = self._plan(measurements, t_s)
        codes, gate_est = work.codes, work.gate_est
        if self.target < self.n_gates:
            self._bring(self.target)
        t1 = time.perf_counter_ns()
        passed = self._select_target(t_s, pos) if all(map(math.isfinite, pos)) else []
        if self.target >= self.n_gates:
            return self._after_last_gate(t_s, pos, vel, passed, codes, gate_est, (t1 - t0) / 1e3)
        rel_pos, rel_vel, age = self._relative(pos, vel)
        if not math.isfinite(age):
            assert self.target_since_s is not None
            age = t_s - self.target_since_s
        t2, obs_l, act_l, command = self._command(rel_pos, rel_vel)
        t3 = time.perf_counter_ns()
        d = self.safety.decide(command, pos, vel, age)
        if not d.hold and d.velocity_m_s != (0.0, 0.0, 0.0):
            self._last_command = d.velocity_m_s
        t4 = time.perf_counter_ns()
        lat = {"tracker": (t1 - t0) / 1e3, "policy": (t3 - t2) / 1e3, "safety": (t4 - t3) / 1e3,
               "total": (t4 - t0) / 1e3}
        return TickOutput(d.velocity_m_s, d.hold, d.reason, d.coasting, self.target, False, passed,
                          obs_l, act_l, age, codes, gate_est, lat, self._yaw_deg(rel_pos, d.hold))

    def _command(self, rel_pos: list[float], rel_vel: list[float]
                 ) -> tuple[int, list[float] | None, list[float] | None,
                            tuple[float, float, float] | None]:
        """Contract v1: the observation, the policy's action and its velocity command (NaN for
        a non-finite action, None without an observation), and when the policy started."""
        obs_l = act_l = None
        command: tuple[float, float, float] | None = None
        try:
            obs = contract.observation_scalar(self.scenario, rel_pos, rel_vel)
        except ContractError:
            obs = None
        t2 = time.perf_counter_ns()
        if obs is not None:
            action = self.policy.act(obs)
            if isinstance(action, np.ndarray) and action.ndim == 1:
                act_l = [float(x) for x in action.tolist()]
            else:
                act_l = [float(x) for x in np.atleast_1d(np.asarray(action, dtype=np.float64))]
            obs_l = [float(x) for x in obs.tolist()]
            if all(map(math.isfinite, act_l)):
                if isinstance(action, int | np.integer):
                    command = contract.action_to_velocity_scalar(self.scenario, [action],
                                                                 self.v_max_m_s)
                else:
                    command = contract.action_to_velocity_scalar(self.scenario, act_l,
                                                                 self.v_max_m_s)
            else:
                command = (math.nan, math.nan, math.nan)
        return t2, obs_l, act_l, command

    def _yaw_deg(self, rel_pos: list[float] | None, hold: bool) -> float:
        """The yaw setpoint sent with this tick's velocity: contract v1 always flies yaw 0."""
        return 0.0

    def _after_last_gate(self, t_s: float, pos: list[float], vel: list[float], passed: list[int],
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
                              passed, None, None, 0.0, codes, gate_est, lat, self._yaw_deg(None, True))
        return TickOutput((0.0, 0.0, 0.0), False, "done", False, self.target, True, passed,
                          None, None, 0.0, codes, gate_est, lat, self._yaw_deg(None, True))


class PoseHistory:
    """Telemetry poses stamped with the daemon's clock on arrival; linear interpolation in time.

    Bounded (``maxlen`` samples, ~2 s at 30 Hz by default). Yaw is interpolated on the circle.
    """

    def __init__(self, maxlen: int = 64) -> None:
        self._t: deque[float] = deque(maxlen=maxlen)
        self._pos: deque[np.ndarray] = deque(maxlen=maxlen)
        self._vel: deque[np.ndarray] = deque(maxlen=maxlen)
        self._yaw: deque[float] = deque(maxlen=maxlen)

    def __len__(self) -> int:
        return len(self._t)

    def add(self, t_s: float, pos_m: np.ndarray, vel_m_s: np.ndarray, yaw_rad: float) -> None:
        if self._t and t_s < self._t[-1]:
            return  # a monotonic clock never goes back; a sample that does is discarded
        self._t.append(t_s)
        self._pos.append(np.asarray(pos_m, dtype=np.float64).reshape(3))
        self._vel.append(np.asarray(vel_m_s, dtype=np.float64).reshape(3))
        self._yaw.append(float(yaw_rad))

    def latest(self) -> tuple[float, np.ndarray, np.ndarray, float] | None:
        if not self._t:
            return None
        return self._t[-1], self._pos[-1], self._vel[-1], self._yaw[-1]

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray, float] | None:
        """(pos, vel, yaw) at ``t_s``; clamped to the oldest / newest sample outside the span."""
        if not self._t:
            return None
        ts = list(self._t)
        i = bisect.bisect_left(ts, t_s)
        if i <= 0:
            return self._pos[0], self._vel[0], self._yaw[0]
        if i >= len(ts):
            return self._pos[-1], self._vel[-1], self._yaw[-1]
        t0, t1 = ts[i - 1], ts[i]
        w = 0.0 if t1 <= t0 else (t_s - t0) / (t1 - t0)
        pos = self._pos[i - 1] + w * (self._pos[i] - self._pos[i - 1])
        vel = self._vel[i - 1] + w * (self._vel[i] - self._vel[i - 1])
        dy = math.remainder(self._yaw[i] - self._yaw[i - 1], 2 * math.pi)
        return pos, vel, self._yaw[i - 1] + w * dy

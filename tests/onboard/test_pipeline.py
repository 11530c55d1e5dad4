"""The pure pipeline: target selection, observation via the contract, the pose history."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard import contract
from onboard.course import load_course
from onboard.estimation import BatchedPendulumEKF, BatchedTracker, CVTracker, PendulumEKF, TrackerConfig
from onboard.params import VelocityLimits
from onboard.pipeline import Measurement, Pipeline, PoseHistory
from onboard.safety import Safety, SafetyConfig

COURSE = load_course(None)
SC = contract.Scenario("3d", "dynamic", "random", "continuous")


class Pursuit:
    """action = obs[0:3], what the pursuit ONNX model does, without onnxruntime."""

    def __init__(self) -> None:
        self.seen: list[np.ndarray] = []

    def act(self, obs: np.ndarray) -> np.ndarray:
        self.seen.append(obs.copy())
        return obs[:3].copy()


class NanPolicy:
    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.full(3, np.nan, dtype=np.float32)


def _pipeline(policy=None) -> Pipeline:
    lim = VelocityLimits(5.0, 3.0, 1.5, 3.0)
    return Pipeline(COURSE, SC, policy or Pursuit(),
                    Safety(SafetyConfig.from_box(COURSE.world, lim, 3.0)))


def _meas(gi: int, t: float, z) -> Measurement:
    return Measurement(gi, t, tuple(float(x) for x in z), 8.0)


def test_flies_towards_the_detected_gate() -> None:
    p = _pipeline()
    drone = np.array([0.0, 0.0, -2.5])
    gate = np.array([8.0, 1.0, -2.5])
    out = p.tick(0.0, drone, np.zeros(3), [_meas(0, -0.03, gate)])
    assert out.target == 0 and not out.hold
    v = np.array(out.velocity_m_s)
    assert np.linalg.norm(v) == pytest.approx(3.0)
    direction = (gate - drone) / np.linalg.norm(gate - drone)
    assert v / 3.0 == pytest.approx(direction, abs=1e-6)
    assert out.codes == ["init"]


def test_relative_prediction_matches_the_batched_tracker() -> None:
    p = _pipeline()
    ref = BatchedTracker(2, p.tracker_cfg)
    t = 0.0
    for k in range(20):
        t = 0.05 * k
        z = (8.0, 0.5 * math.sin(t), -2.5 + 0.1 * t)
        ms = [_meas(0, t - 0.01, z), _meas(1, t - 0.01, (16.0, 0.0, -2.4))]
        p.tick(t, np.array([0.1 * k, 0.0, -2.5]), np.array([1.0, 0.2, 0.0]), ms)
        if k:
            ref.predict(0.04)
        ref.update(np.array([z, (16.0, 0.0, -2.4)]), np.full(2, 8.0))
        ref.predict(0.01)
    drone, vel = np.array([2.0, 0.1, -2.4]), np.array([1.0, 0.2, -0.1])
    fast_pos, fast_vel, _ = p._relative(drone.tolist(), vel.tolist())
    assert isinstance(p.trackers[0], CVTracker)
    rp, rv = ref.relative_prediction(np.tile(drone, (2, 1)), np.tile(vel, (2, 1)), 3.0)
    np.testing.assert_allclose(fast_pos, rp[0], atol=1e-12)
    np.testing.assert_allclose(fast_vel, rv[0], atol=1e-12)


class RandomPolicy:
    """Deterministic in the observation (both pipelines must see the same obs to agree), with
    an occasional NaN action and a stop."""

    def __init__(self, act_dim: int, discrete: bool = False) -> None:
        self.w = np.random.default_rng(5).standard_normal((act_dim, 5)).astype(np.float32)
        self.discrete = discrete

    def act(self, obs: np.ndarray):
        x = np.zeros(5, dtype=np.float32)
        x[: obs.shape[0]] = obs
        a = np.tanh(self.w[:, : obs.shape[0]] @ obs + 0.3).astype(np.float32)
        if self.discrete:
            return int(np.argmax(a))
        h = int(abs(float(obs.sum())) * 1e6) % 50
        if h == 0:
            a[:] = np.nan
        elif h == 1:
            a[:] = 0.0
        return a


def _random_measurements(rng: np.random.Generator, t: float, last_t: float,
                         pos: np.ndarray) -> list[Measurement]:
    ms = []
    for _frame in range(int(rng.integers(0, 3))):
        cap = float(rng.uniform(last_t - 0.08, t))  # some older than the trackers' clock
        for gi in range(2):
            u = rng.uniform()
            if u < 0.2:
                continue
            c = np.array([8.0 * (gi + 1), 0.8 * math.sin(0.9 * cap + gi), -2.5])
            z = c + 0.03 * rng.standard_normal(3)
            rng_m = float(np.linalg.norm(c - pos))
            if u < 0.25:
                z = z + rng.normal(0.0, 4.0, 3)  # outlier
            elif u < 0.27:
                z[1] = math.nan
            elif u < 0.29:
                rng_m = math.nan
            elif u < 0.3:
                gi = 5  # bad index
            ms.append(Measurement(gi, cap, (float(z[0]), float(z[1]), float(z[2])), rng_m))
            if u > 0.97:  # the same gate twice in one frame: the last one counts
                ms.append(Measurement(gi, cap, (float(z[0]) + 0.01, float(z[1]), float(z[2])),
                                      rng_m))
    rng.shuffle(ms)
    return ms


def _same(a, b) -> bool:
    return np.array_equal(np.asarray(a, dtype=float), np.asarray(b, dtype=float), equal_nan=True)


@pytest.mark.parametrize("scenario", ["3d-RSP_DG-continuous", "3d-FSP_SG-continuous",
                                      "2d-RSP_DG-continuous", "2d-RSP_DG-discrete"])
@pytest.mark.parametrize("seed", [0, 1])
def test_random_flights_repeat_exactly_and_cover_the_branches(scenario: str, seed: int) -> None:
    """Two pipelines fed the same inputs give the same outputs, bit for bit (what replay
    relies on), through every branch that matters: dropouts, outliers, NaN poses, late and
    duplicated measurements, a second flight."""
    sc = contract.Scenario.from_name(scenario)
    lim = VelocityLimits(5.0, 3.0, 1.5, 3.0)
    kind = "pendulum_ekf" if sc.dims == "3d" and sc.gates == "dynamic" and seed else "cv"
    pipes = [Pipeline(COURSE, sc, RandomPolicy(sc.act_dim, sc.actions == "discrete"),
                      Safety(SafetyConfig.from_box(COURSE.world, lim, 3.0)), None, 3.0, 0.3,
                      tracker_kind=kind) for _ in range(2)]
    rng = np.random.default_rng(seed)
    t, last_t = 10.0, 10.0
    reasons: set[str] = set()
    codes: set[str] = set()
    for k in range(700):
        t += float(rng.choice([0.05, rng.uniform(0.0, 0.12)]))
        pos = np.array([-1.0 + 0.03 * (k % 600), 0.5 * math.sin(0.01 * k), -2.5])
        pos = pos + 0.05 * rng.standard_normal(3)
        vel = np.array([1.5, 0.1, 0.0]) + 0.1 * rng.standard_normal(3)
        if rng.uniform() < 0.01:
            pos[1] = math.nan
        ms = _random_measurements(rng, t, last_t, pos)
        last_t = t
        if k == 600:
            for p in pipes:  # a second flight on the same pipelines
                p.begin_flight()
        a, b = (p.tick(t, pos, vel, ms) for p in pipes)
        assert a.velocity_m_s == b.velocity_m_s, k
        assert (a.hold, a.reason, a.coasting, a.target, a.done, a.passed, a.codes) == (
            b.hold, b.reason, b.coasting, b.target, b.done, b.passed, b.codes), k
        assert _same(a.detection_age_s, b.detection_age_s) and a.obs == b.obs
        assert (a.action is None) == (b.action is None)
        assert a.action is None or _same(a.action, b.action)
        assert _same(a.gate_est_m, b.gate_est_m)
        reasons.add(a.reason)
        codes.update(a.codes)
    assert {"coasting", "done", "fly_through", "state_nonfinite"} <= reasons
    assert {"init", "ok", "gated", "nonfinite", "bad_index"} <= codes


@pytest.mark.parametrize("tracker_kind", ["cv", "pendulum_ekf"])
def test_warm_changes_nothing(tracker_kind: str) -> None:
    """A pipeline warmed before every tick gives exactly the outputs of one that is not (the
    daemon warms, replay does not: replay exactness depends on this)."""
    lim = VelocityLimits(5.0, 3.0, 1.5, 3.0)
    pipes = [Pipeline(COURSE, SC, RandomPolicy(3), Safety(SafetyConfig.from_box(COURSE.world, lim,
                                                                                3.0)), None, 3.0,
                      0.3, tracker_kind=tracker_kind) for _ in range(2)]
    pipes[0].warm(0.0)  # before any tick: nothing to do
    rng = np.random.default_rng(3)
    t = last_t = 10.0
    n_warm_done = 0
    for k in range(500):
        t += 0.05
        pos = np.array([-1.0 + 0.04 * k, 0.3, -2.5]) + 0.05 * rng.standard_normal(3)
        vel = np.array([2.0, 0.0, 0.0])
        ms = _random_measurements(rng, t, last_t, pos)
        last_t = t
        pipes[0].warm(t)
        n_warm_done += pipes[0]._last_pose is not None
        a, b = (p.tick(t, pos, vel, ms) for p in pipes)
        assert (a.velocity_m_s, a.hold, a.reason, a.target, a.passed, a.codes) == (
            b.velocity_m_s, b.hold, b.reason, b.target, b.passed, b.codes), k
        assert _same(a.gate_est_m, b.gate_est_m) and a.obs == b.obs
    assert pipes[0].target == pipes[1].target == 2 and n_warm_done == 499
    assert pipes[0].tracker_kind == tracker_kind
    assert pipes[0].safety.nonfinite_total == pipes[1].safety.nonfinite_total > 0


def test_target_switches_when_the_drone_crosses_the_gate_plane() -> None:
    p = _pipeline()
    gates = [np.array([8.0, 0.0, -2.5]), np.array([16.0, 0.0, -2.5])]
    out = p.tick(0.0, np.array([7.0, 2.0, -2.5]), np.zeros(3),
                 [_meas(0, 0.0, gates[0]), _meas(1, 0.0, gates[1])])
    assert out.target == 0 and out.passed == []
    out = p.tick(0.05, np.array([8.01, 2.0, -2.5]), np.zeros(3),
                 [_meas(0, 0.05, gates[0]), _meas(1, 0.05, gates[1])])
    assert out.passed == [0] and out.target == 1
    out = p.tick(0.1, np.array([16.5, 2.0, -2.5]), np.zeros(3), [_meas(1, 0.1, gates[1])])
    assert out.passed == [1] and out.done and out.velocity_m_s == (0.0, 0.0, 0.0)


def test_target_switches_within_reach_radius_of_the_estimate() -> None:
    p = _pipeline()
    gate = np.array([8.0, 0.0, -2.5])
    p.tick(0.0, np.array([6.0, 0.0, -2.5]), np.zeros(3), [_meas(0, 0.0, gate)])
    out = p.tick(0.05, gate - np.array([0.3, 0.0, 0.0]), np.zeros(3), [_meas(0, 0.05, gate)])
    assert out.passed == [0] and out.target == 1


def test_unseen_target_uses_the_nominal_centre_and_ages() -> None:
    p = _pipeline()
    out = p.tick(1.0, np.array([0.0, 0.0, -2.5]), np.zeros(3), [])
    assert out.detection_age_s == 0.0
    want = np.array(COURSE.nominal_centre_m(0)) - np.array([0.0, 0.0, -2.5])
    v = np.array(out.velocity_m_s)
    assert v / np.linalg.norm(v) == pytest.approx(want / np.linalg.norm(want))
    out = p.tick(3.0, np.array([0.0, 0.0, -2.5]), np.zeros(3), [])
    assert out.hold and out.reason == "detection_lost"


def test_nan_policy_gives_zero_then_hold() -> None:
    p = _pipeline(NanPolicy())
    gate = (8.0, 0.0, -2.5)
    holds = []
    for k in range(3):
        out = p.tick(0.05 * k, np.array([0.0, 0.0, -2.5]), np.zeros(3), [_meas(0, 0.05 * k, gate)])
        assert out.velocity_m_s == (0.0, 0.0, 0.0)
        holds.append(out.hold)
    assert holds == [False, False, True]


def test_begin_flight_resets_the_nonfinite_streak() -> None:
    p = _pipeline(NanPolicy())
    for k in range(2):
        p.tick(0.05 * k, np.array([0.0, 0.0, -2.5]), np.zeros(3),
               [_meas(0, 0.05 * k, (8, 0, -2.5))])
    p.begin_flight()
    out = p.tick(0.1, np.array([0.0, 0.0, -2.5]), np.zeros(3), [_meas(0, 0.1, (8, 0, -2.5))])
    assert not out.hold


def test_bad_gate_index_is_counted_not_fused() -> None:
    p = _pipeline()
    out = p.tick(0.0, np.array([0.0, 0.0, -2.5]), np.zeros(3), [_meas(7, 0.0, (8, 0, -2.5))])
    assert out.codes == ["bad_index"] and not p.has_track(0)


def test_pose_history_interpolates_and_clamps() -> None:
    h = PoseHistory(maxlen=4)
    assert h.at(0.0) is None
    h.add(1.0, np.array([0.0, 0, 0]), np.zeros(3), 0.0)
    h.add(2.0, np.array([2.0, 0, 0]), np.ones(3), math.pi - 0.1)
    pos, vel, yaw = h.at(1.5)
    assert pos[0] == pytest.approx(1.0) and vel[0] == pytest.approx(0.5)
    assert h.at(0.0)[0][0] == 0.0 and h.at(9.0)[0][0] == 2.0
    h.add(3.0, np.array([4.0, 0, 0]), np.zeros(3), -math.pi + 0.1)  # across the +-pi seam
    _, _, yaw = h.at(2.5)
    assert abs(math.remainder(yaw - math.pi, 2 * math.pi)) < 1e-9
    h.add(2.5, np.array([9.0, 0, 0]), np.zeros(3), 0.0)  # out of order: ignored
    assert h.latest()[0] == 3.0
    for t in (4.0, 5.0, 6.0):
        h.add(t, np.zeros(3), np.zeros(3), 0.0)
    assert len(h) == 4


@pytest.mark.parametrize("tracker_kind", ["cv", "pendulum_ekf"])
def test_pipeline_observes_what_the_training_env_observes(tracker_kind: str) -> None:
    """With the policy's tracker kind the pipeline's observation is the one the env's batched
    tracker gives (for the pendulum EKF: the pendulum's prediction at t + tau, not a straight
    line)."""
    from sitl.world import sample_gates

    lim = VelocityLimits(5.0, 3.0, 1.5, 3.0)
    cfg = TrackerConfig(meas_noise_m=0.03, meas_noise_per_m=0.01, max_coast_s=1e4)
    p = Pipeline(COURSE, SC, Pursuit(), Safety(SafetyConfig.from_box(COURSE.world, lim, 3.0)), cfg,
                 tracker_kind=tracker_kind)
    batched = (BatchedPendulumEKF(np.array([COURSE.gates[0].pivot_m]), cfg)
               if tracker_kind == "pendulum_ekf" else BatchedTracker(1, cfg))
    gates = sample_gates(COURSE, np.random.default_rng(5), n=1, dynamic=True)
    rng = np.random.default_rng(6)
    drone = np.array([-1.0, 0.5, -2.5])
    vel = np.array([1.0, 0.0, 0.0])
    for k in range(60):
        t = k * contract.DT_S
        c = gates.centres_m(t)[0, 0]
        z = c + 0.05 * rng.normal(size=3)
        r = float(np.linalg.norm(c - drone))
        out = p.tick(t, drone, vel, [Measurement(0, t, tuple(z), r)])
        if k:
            batched.predict(contract.DT_S)
        batched.update(z.reshape(1, 3), np.array([r]))
        rp, rv = batched.relative_prediction(drone.reshape(1, 3), vel.reshape(1, 3),
                                             contract.V_MAX_M_S)
        want = contract.observation(SC, rp[0], rv[0])
        np.testing.assert_allclose(out.obs, want, atol=1e-6)
        drone = drone + vel * contract.DT_S
    want_type = PendulumEKF if tracker_kind == "pendulum_ekf" else CVTracker
    assert p.tracker_kind == tracker_kind and isinstance(p.trackers[0], want_type)


def test_pendulum_ekf_needs_a_3d_dynamic_scenario() -> None:
    lim = VelocityLimits(5.0, 3.0, 1.5, 3.0)
    with pytest.raises(ValueError, match="pendulum_ekf needs a 3D dynamic-gate scenario"):
        Pipeline(COURSE, contract.Scenario("3d", "static", "random"), Pursuit(),
                 Safety(SafetyConfig.from_box(COURSE.world, lim, 3.0)), tracker_kind="pendulum_ekf")


class _ReferenceTrackers:
    """The tracker semantics stated independently of the pipeline: every tracker gets every
    frame's predict (capture order, never back in time) and its own gate's last detection in
    that frame, then the predict to the tick."""

    def __init__(self, trackers: list) -> None:
        self.trackers = [tr.copy() for tr in trackers]
        self.t_s: float | None = None

    def _advance(self, t_s: float) -> None:
        if self.t_s is None or t_s > self.t_s:
            dt = 0.0 if self.t_s is None else t_s - self.t_s
            self.t_s = t_s
            for tr in self.trackers:
                if dt > 0.0:
                    tr.predict(dt)

    def tick(self, t_s: float, ms: list) -> None:
        frames: dict[float, dict] = {}
        for m in sorted(ms, key=lambda m: m.capture_s):
            if 0 <= m.gate_index < len(self.trackers):
                frames.setdefault(m.capture_s, {})[m.gate_index] = m
        for capture_s, row in frames.items():
            self._advance(capture_s)
            for k, m in row.items():
                rng = m.range_m if math.isfinite(m.range_m) else math.inf
                self.trackers[k].update(list(m.z_world_m), rng)
        self._advance(t_s)


@pytest.mark.parametrize(("scenario", "tracker_kind"), [
    ("3d-RSP_DG-continuous", "cv"), ("3d-RSP_DG-continuous", "pendulum_ekf"),
    ("2d-RSP_DG-discrete", "cv")])
def test_deferred_tracker_work_changes_no_number(scenario: str, tracker_kind: str) -> None:
    """The daemon ticks with ``defer=True`` (only the target's tracker before the setpoint) and
    settles after the send; sometimes the settle is left to the next tick. Once settled, every
    tracker equals the reference semantics, and every output and code equal a pipeline that does
    all the work in the tick, bit for bit, through target switches, dropouts and outliers."""
    sc = contract.Scenario.from_name(scenario)
    lim = VelocityLimits(5.0, 3.0, 1.5, 3.0)
    pipes = [Pipeline(COURSE, sc, RandomPolicy(sc.act_dim, sc.actions == "discrete"),
                      Safety(SafetyConfig.from_box(COURSE.world, lim, 3.0)), None, 3.0, 0.3,
                      tracker_kind=tracker_kind) for _ in range(2)]
    ref = _ReferenceTrackers(pipes[0].trackers)
    rng = np.random.default_rng(7)
    t = last_t = 10.0
    pending = None
    n_deferred = n_checked = 0
    for k in range(600):
        t += 0.05
        pos = np.array([-1.0 + 0.03 * k, 0.4 * math.sin(0.02 * k), -2.5]) + 0.05 * rng.standard_normal(3)
        vel = np.array([1.5, 0.0, 0.0])
        ms = _random_measurements(rng, t, last_t, pos)
        last_t = t
        a = pipes[0].tick(t, pos, vel, ms, defer=True)
        n_deferred += len(pipes[0]._work.todo) if pipes[0]._work is not None else 0
        b = pipes[1].tick(t, pos, vel, ms)
        ref.tick(t, ms)
        assert a.velocity_m_s == b.velocity_m_s and a.target == b.target and a.obs == b.obs, k
        if pending is not None:  # the previous tick's output, settled by this tick
            pa, pb = pending
            assert pa.codes == pb.codes and _same(pa.gate_est_m, pb.gate_est_m), k - 1
        if rng.uniform() < 0.7:
            pipes[0].settle()
            assert a.codes == b.codes and "" not in a.codes and _same(a.gate_est_m, b.gate_est_m), k
            for ta, tb, tr in zip(pipes[0].trackers, pipes[1].trackers, ref.trackers, strict=True):
                assert _same(ta.x, tr.x) and _same(ta.P, tr.P) and _same(tb.x, tr.x), k
            n_checked += 1
            pending = None
        else:
            pending = (a, b)
    assert pipes[0].target == pipes[1].target == 2 and n_deferred > 100 and n_checked > 300

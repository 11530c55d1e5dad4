"""Gate trackers: the CV filter and the pendulum EKF, on filterpy and batched."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.course import load_course
from onboard.estimation import config as est
from onboard.estimation import (
    CHI2_999,
    SWINGING_GATE_CV,
    BatchedTracker,
    CVTracker,
    PendulumEKF,
    PendulumEKFConfig,
    TrackerConfig,
    TrackerError,
    code_name,
    make_tracker,
)
from sitl.world import sample_gates
from tests.benchmarks.tracker_throughput import approach_errors, rmse_swinging_gate

DT = 0.05


def _started(cfg: TrackerConfig | None = None, z=(8.0, 0.5, -2.5)) -> CVTracker:
    tr = CVTracker(cfg or TrackerConfig())
    assert code_name(tr.update(np.array(z), 8.0)) == "init"
    for _ in range(20):
        tr.predict(DT)
        tr.update(np.array(z), 8.0)
    return tr


# --------------------------------------------------------------------------------------------
# Batched forms (their equality with the filterpy forms: test_estimator_equivalence.py)


def test_batched_uninitialised_rows_are_nan_and_reset_mask() -> None:
    bt = BatchedTracker(3)
    z = np.array([[1.0, 2.0, 3.0], [np.nan] * 3, [4.0, 5.0, 6.0]])
    codes = bt.update(z, np.array([1.0, np.nan, 2.0]))
    assert list(codes) == [est.CODE_INIT, est.CODE_NONE, est.CODE_INIT]
    rp, _ = bt.relative_prediction(np.zeros((3, 3)), np.zeros((3, 3)), 3.0)
    assert np.all(np.isfinite(rp[[0, 2]])) and np.all(np.isnan(rp[1]))
    bt.reset(np.array([True, False, False]))
    assert list(bt.initialized) == [False, False, True]
    np.testing.assert_array_equal(bt.x[2, :3], [4.0, 5.0, 6.0])


def test_batched_codes() -> None:
    bt = BatchedTracker(5, TrackerConfig(max_consecutive_rejects=0))
    base = np.tile([8.0, 0.0, -2.5], (5, 1))
    bt.update(base, np.full(5, 8.0))
    bt.predict(DT)
    z = base.copy()
    z[1] = np.nan
    z[2, 0] = np.inf
    z[3, 2] = np.nan
    z[4] += 10.0  # with zero tolerated rejects this re-initialises at once
    codes = bt.update(z, np.full(5, 8.0))
    assert [est.CODE_NAMES[c] for c in codes] == ["ok", "none", "nonfinite", "nonfinite", "reinit"]
    bt2 = BatchedTracker(1)
    bt2.update(base[:1], np.array([8.0]))
    assert bt2.update(base[:1] + 10.0, np.array([8.0]))[0] == est.CODE_GATED


# --------------------------------------------------------------------------------------------
# Single tracker behaviour


def test_predict_ahead_leaves_state_bit_identical() -> None:
    for tracker in (_started(), _ekf_started()):
        x0 = tracker.x.copy()
        p0 = tracker.P.copy()
        tracker.predict_ahead(2.0)
        tracker.relative_prediction(np.zeros(3), np.zeros(3), 3.0)
        assert np.array_equal(tracker.x, x0) and np.array_equal(tracker.P, p0)
    bt = BatchedTracker(4)
    bt.update(np.ones((4, 3)), np.ones(4))
    bt.predict(DT)
    x0, p0 = bt.x.copy(), bt.P.copy()
    bt.predict_ahead(np.array([0.0, 1.0, 2.0, 3.0]))
    bt.relative_prediction(np.zeros((4, 3)), np.zeros((4, 3)), 3.0)
    assert np.array_equal(bt.x, x0) and np.array_equal(bt.P, p0)


@pytest.mark.parametrize(
    "bad, reason",
    [
        (np.array([18.0, 0.5, -2.5]), "gated"),  # a 10 m jump
        (np.array([np.nan, 0.5, -2.5]), "nonfinite"),
        (np.array([8.0, np.inf, -2.5]), "nonfinite"),
    ],
)
def test_rejected_measurements_leave_state_untouched(bad: np.ndarray, reason: str) -> None:
    tr = _started()
    tr.predict(DT)
    x0, p0 = tr.x.copy(), tr.P.copy()
    assert code_name(tr.update(bad, 8.0)) == reason
    assert np.array_equal(tr.x, x0) and np.array_equal(tr.P, p0)
    if reason == "gated":
        assert tr.mahalanobis2 > CHI2_999[3]


def test_nonfinite_range_is_refused() -> None:
    tr = _started()
    x0 = tr.x.copy()
    assert code_name(tr.update(np.array([8.0, 0.5, -2.5]), math.inf)) == "nonfinite"
    assert np.array_equal(tr.x, x0)
    with pytest.raises(ValueError, match="range_m"):
        tr.update(np.array([8.0, 0.5, -2.5]), -1.0)


def test_reinit_after_max_consecutive_rejects() -> None:
    cfg = TrackerConfig(max_consecutive_rejects=3)
    tr = _started(cfg)
    jumped = np.array([18.0, 0.5, -2.5])
    reasons = []
    for _ in range(4):
        tr.predict(DT)
        reasons.append(code_name(tr.update(jumped, 8.0)))
    assert reasons == ["gated", "gated", "gated", "reinit"]
    np.testing.assert_array_equal(tr.x[:3], jumped)
    np.testing.assert_array_equal(tr.x[3:], 0.0)
    tr.predict(DT)
    assert code_name(tr.update(jumped, 8.0)) == "ok"


def test_accepted_update_resets_reject_count() -> None:
    tr = _started(TrackerConfig(max_consecutive_rejects=2))
    good = np.array([8.0, 0.5, -2.5])
    jumped = good + np.array([10.0, 0.0, 0.0])
    reasons = []
    for z in (jumped, jumped, good, jumped, jumped):
        tr.predict(DT)
        reasons.append(code_name(tr.update(z, 8.0)))
    assert reasons == ["gated", "gated", "ok", "gated", "gated"]


def test_dropouts_coast_then_lose_track() -> None:
    tr = _started(TrackerConfig(max_coast_s=0.5))
    p_before = tr.P[0, 0]
    assert not tr.coasting and not tr.lost
    for _ in range(5):
        tr.predict(DT)
        assert code_name(tr.update(None)) == "none"
    assert tr.coasting and not tr.lost and tr.P[0, 0] > p_before
    for _ in range(6):
        tr.predict(DT)
        tr.update(None)
    assert tr.lost and not tr.coasting
    assert tr.time_since_update_s == pytest.approx(11 * DT)


def test_before_init() -> None:
    tr = CVTracker()
    tr.predict(DT)
    assert not tr.initialized and tr.lost
    assert code_name(tr.update(None)) == "none"
    assert code_name(tr.update(np.array([np.nan, 0.0, 0.0]))) == "nonfinite"
    with pytest.raises(TrackerError):
        tr.relative_prediction(np.zeros(3), np.zeros(3), 3.0)
    with pytest.raises(TrackerError):
        tr.predict_ahead(1.0)


def test_cv_tracks_constant_velocity_and_relative_prediction() -> None:
    rng = np.random.default_rng(0)
    tr = CVTracker()
    vel = np.array([0.0, 0.8, -0.3])
    p = np.array([8.0, 0.0, -2.5])
    v_est = []
    for k in range(400):
        tr.predict(DT)
        p = p + vel * DT
        tr.update(p + 0.03 * rng.normal(size=3), 0.0)
        if k >= 200:
            v_est.append(tr.x[3:])
    # q = 1.5 makes the single estimate noisy (~0.4 m/s); its mean must be unbiased
    np.testing.assert_allclose(np.mean(v_est, axis=0), vel, atol=0.1)
    drone = np.array([0.0, 0.0, -2.5])
    dvel = np.array([3.0, 0.0, 0.0])
    rel_pos, rel_vel = tr.relative_prediction(drone, dvel, 3.0)
    x = tr.x
    tau = np.linalg.norm(x[:3] - drone) / 3.0
    np.testing.assert_allclose(rel_pos, x[:3] + tau * x[3:] - drone, rtol=0, atol=1e-12)
    np.testing.assert_allclose(rel_vel, x[3:] - dvel, rtol=0, atol=1e-12)
    assert np.linalg.norm(x[:3] - p) < 0.1


def test_dims2_reports_zero_z() -> None:
    tr = CVTracker(TrackerConfig(dims=2))
    tr.update(np.array([8.0, 1.0, -2.5]), 8.0)  # the extra z is ignored
    rel_pos, rel_vel = tr.relative_prediction(np.array([0.0, 0.0, -1.0]), np.ones(3), 3.0)
    assert rel_pos[2] == 0.0 and rel_vel[2] == 0.0
    np.testing.assert_allclose(rel_pos[:2], [8.0, 1.0])


def test_update_relative_uses_range_noise() -> None:
    near, far = CVTracker(), CVTracker()
    drone = np.array([1.0, 0.0, -2.0])
    near.update_relative(np.array([1.0, 0.0, 0.0]), drone)
    far.update_relative(np.array([20.0, 0.0, 0.0]), drone)
    np.testing.assert_array_equal(near.x[:3], [2.0, 0.0, -2.0])
    assert near.P[0, 0] == pytest.approx((0.03 + 0.01 * 1.0) ** 2)
    assert far.P[0, 0] == pytest.approx((0.03 + 0.01 * 20.0) ** 2)


# --------------------------------------------------------------------------------------------
# Swinging gates: prediction at t + tau


def test_cv_prediction_beats_raw_detection_on_swinging_gate() -> None:
    tracker_rmse, raw_rmse = rmse_swinging_gate(episodes=80, seed=11, cfg=SWINGING_GATE_CV)
    assert tracker_rmse < raw_rmse


def test_ekf_prediction_beats_raw_detection_on_swinging_gate() -> None:
    tracker_rmse, raw_rmse = rmse_swinging_gate(episodes=40, seed=12, kind="pendulum_ekf")
    assert tracker_rmse < 0.8 * raw_rmse


def _ekf_started() -> PendulumEKF:
    tr = make_tracker("pendulum_ekf", pivot_m=np.array([8.0, 0.0, 0.0]))
    assert isinstance(tr, PendulumEKF)
    for k in range(40):
        th = 0.3 * math.sin(0.7 * k * DT)
        if k:
            tr.predict(DT)
        tr.update(np.array([8.0, 2.5 * math.sin(th), -2.5 * math.cos(th)]), 8.0)
    return tr


def _swing(seed: int, noisy: bool, seconds: float, tau_s: float):
    course = load_course()
    rng = np.random.default_rng(seed)
    gates = sample_gates(course, rng, n=1)
    pivot = gates.pivot_m[0, 0]
    ekf = make_tracker("pendulum_ekf", pivot_m=pivot)
    cv = make_tracker("cv", SWINGING_GATE_CV)
    errs: dict[str, list[float]] = {"ekf": [], "cv": [], "now": []}
    steps = round(seconds / DT)
    for k in range(steps):
        t = k * DT
        c = gates.centres_m(t)[0, 0]
        z = c + (0.11 * rng.normal(size=3) if noisy else 0.0)
        for tr in (ekf, cv):
            if k:
                tr.predict(DT)
            tr.update(z, 8.0)
        if k > steps // 2:
            later = gates.centres_m(t + tau_s)[0, 0]
            errs["ekf"].append(float(np.linalg.norm(ekf.predict_ahead(tau_s)[0] - later)))
            errs["cv"].append(float(np.linalg.norm(cv.predict_ahead(tau_s)[0] - later)))
            errs["now"].append(float(np.linalg.norm(ekf.predict_ahead(0.0)[0] - c)))
    rms = {key: float(np.sqrt(np.mean(np.square(v)))) for key, v in errs.items()}
    return ekf, gates, rms


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ekf_converges_on_noiseless_swing(seed: int) -> None:
    ekf, gates, rms = _swing(seed, noisy=False, seconds=30.0, tau_s=2.0)
    assert rms["now"] < 0.01
    assert ekf.x[2] == pytest.approx(gates.omega_rad_s[0, 0], abs=0.01)
    assert ekf.x[3] == pytest.approx(gates.rod_length_m[0, 0], abs=0.01)
    assert rms["ekf"] < 0.05
    t_end = 30.0 - DT
    np.testing.assert_allclose(
        ekf.predict_ahead(0.0)[1], gates.velocities_m_s(t_end)[0, 0], atol=0.01
    )


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ekf_converges_on_noisy_swing_and_beats_cv_at_2s(seed: int) -> None:
    ekf, gates, rms = _swing(seed, noisy=True, seconds=30.0, tau_s=2.0)
    assert ekf.x[2] == pytest.approx(gates.omega_rad_s[0, 0], abs=0.05)
    assert rms["now"] < 0.11  # better than one raw detection's per-axis sigma
    assert rms["ekf"] < 0.5 * rms["cv"]


def test_ekf_gates_and_reinits() -> None:
    ekf = _ekf_started()
    x0 = ekf.x.copy()
    ekf.predict(DT)
    x1, p1 = ekf.x.copy(), ekf.P.copy()
    assert not np.array_equal(x0, x1)
    res = code_name(ekf.update(np.array([8.0, 12.0, -2.5]), 8.0))
    assert res == "gated" and np.array_equal(ekf.x, x1) and np.array_equal(ekf.P, p1)
    assert code_name(ekf.update(np.array([8.0, np.nan, -2.5]), 8.0)) == "nonfinite"
    reasons = [code_name(ekf.update(np.array([8.0, 12.0, -2.5]), 8.0)) for _ in range(5)]
    assert reasons == ["gated"] * 4 + ["reinit"]


def test_approach_errors_shapes() -> None:
    rng = np.random.default_rng(0)
    gates = sample_gates(load_course(), rng, n=1)
    tr, raw = approach_errors(gates, CVTracker(), 0, rng)
    # 8 m at 3 m/s in 0.05 s steps, stopping 0.3 m short of the pivot
    assert len(tr) == len(raw) == pytest.approx(7.7 / 3.0 / DT, abs=2)


# --------------------------------------------------------------------------------------------
# Configuration


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"dims": 4}, "dims"),
        ({"dims": True}, "dims"),
        ({"accel_noise_m_s2": -1.0}, "accel_noise_m_s2"),
        ({"meas_noise_m": 0.0}, "meas_noise_m"),
        ({"meas_noise_m": math.nan}, "meas_noise_m"),
        ({"meas_noise_per_m": -0.1}, "meas_noise_per_m"),
        ({"init_vel_std_m_s": 0.0}, "init_vel_std_m_s"),
        ({"gate_chi2": -3.0}, "gate_chi2"),
        ({"max_consecutive_rejects": -1}, "max_consecutive_rejects"),
        ({"max_consecutive_rejects": 2.5}, "max_consecutive_rejects"),
        ({"max_coast_s": math.inf}, "max_coast_s"),
    ],
)
def test_config_validation_names_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=rf"^{field}: must be"):
        TrackerConfig(**kwargs)


def test_ekf_config_validation_and_factory() -> None:
    with pytest.raises(ValueError, match=r"^omega_max_rad_s: must be"):
        PendulumEKFConfig(omega_min_rad_s=1.0, omega_max_rad_s=0.5)
    with pytest.raises(ValueError, match=r"^omega_std_rad_s: must be"):
        PendulumEKFConfig(omega_std_rad_s=0.0)
    with pytest.raises(ValueError, match="pivot_m"):
        make_tracker("pendulum_ekf")
    with pytest.raises(ValueError, match="dims"):
        make_tracker("pendulum_ekf", TrackerConfig(dims=2), pivot_m=np.zeros(3))
    with pytest.raises(ValueError, match="kind"):
        make_tracker("ukf")  # type: ignore[arg-type]
    assert isinstance(make_tracker("cv"), CVTracker)
    assert TrackerConfig(dims=2).gate == CHI2_999[2]
    assert TrackerConfig(gate_chi2=4.0).gate == 4.0


def test_predict_rejects_bad_dt() -> None:
    for tracker in (CVTracker(), BatchedTracker(2), _ekf_started()):
        with pytest.raises(ValueError, match="dt_s"):
            tracker.predict(-0.1)
        with pytest.raises(ValueError, match="dt_s"):
            tracker.predict(math.nan)


def test_copy_is_independent_of_the_original() -> None:
    """The pipeline's shadow tick steps copies; the originals must not move (filterpy rebinds
    its arrays, the copy is shallow: this pins that behaviour of filterpy 2.0.0)."""
    for make in (_started, _ekf_started):
        tr = make()
        x0, p0, t0 = tr.x, tr.P, tr.time_since_update_s
        twin = tr.copy()
        for _ in range(3):
            twin.predict(DT)
            assert code_name(twin.update(twin.position_m + 0.01, 8.0)) == "ok"
        twin.update(twin.position_m + 50.0, 8.0)  # gated
        assert not np.array_equal(twin.x, x0) and not np.array_equal(twin.P, p0)
        assert np.array_equal(tr.x, x0) and np.array_equal(tr.P, p0)
        assert tr.time_since_update_s == t0 and tr.rejects == 0
        tr.predict(DT)  # and the other way round
        assert code_name(tr.update(tr.position_m, 8.0)) == "ok"
        assert twin.rejects == 1

"""ScalarPendulumEKF (plain floats, the daemon's per-tick path) against PendulumEKF (numpy)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.estimator import (
    CODE_NAMES,
    CODE_NONE,
    PendulumEKF,
    PendulumEKFConfig,
    ScalarPendulumEKF,
    TrackerConfig,
    TrackerError,
    code_of,
)

CFG = TrackerConfig(meas_noise_m=0.03, meas_noise_per_m=0.01, max_consecutive_rejects=3)


def _detections(seed: int, steps: int):
    """(dt, z or None, range) of one swinging gate with dropouts, outliers, NaN/inf and a jump."""
    rng = np.random.default_rng(seed)
    pivot = np.array([rng.uniform(5, 20), rng.uniform(-1, 1), rng.uniform(-4, -3)])
    rod, amp = rng.uniform(1.2, 2.0), rng.uniform(0.2, 0.45)
    w, ph = rng.uniform(0.45, 0.9), rng.uniform(0, 2 * math.pi)
    t = 0.0
    out = []
    for k in range(steps):
        dt = float(rng.choice([0.05, 0.05, 0.0, rng.uniform(0.001, 0.3)]))
        t += dt
        th = amp * math.sin(w * t + ph)
        z = pivot + rod * np.array([0.0, math.sin(th), -math.cos(th)])
        r = float(rng.uniform(0.5, 15.0))
        z = z + (0.03 + 0.01 * r) * rng.standard_normal(3)
        u = rng.random()
        if u < 0.1:
            z = None  # dropout
        elif u < 0.13:
            z[1:] += rng.choice([-1.0, 1.0], 2) * 3.0  # outlier: gated
        elif u < 0.14:
            z[2] = math.nan  # partial NaN: refused
        elif u < 0.145:
            z[0] = math.inf
        elif u < 0.15:
            r = math.nan  # unknown range with a detection: refused
        elif u < 0.155:
            r = math.inf
        if z is not None and 600 <= k < 610:  # the gate "jumps": gated, then re-initialised
            z[1:] += 3.0
        out.append((dt, z, r))
    return pivot, out


def _assert_close(s: ScalarPendulumEKF, f: PendulumEKF, where: object) -> None:
    assert s.initialized == f.initialized, where
    assert s.time_since_update_s == f.time_since_update_s, where
    assert s.rejects == f._rejects, where
    assert s.lost == f.lost and s.coasting == f.coasting, where
    if math.isnan(f.mahalanobis2):
        assert math.isnan(s.mahalanobis2), where
    else:
        assert s.mahalanobis2 == pytest.approx(f.mahalanobis2, rel=1e-9, abs=1e-9), where
    if f.initialized:
        np.testing.assert_allclose(s.x, f.x, rtol=0, atol=1e-9, err_msg=str(where))
        np.testing.assert_allclose(s.P, f.P, rtol=0, atol=1e-9, err_msg=str(where))
        np.testing.assert_allclose(s.p, f.position_m, rtol=0, atol=1e-9, err_msg=str(where))


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_agrees_with_pendulum_ekf_over_1000_steps(seed: int) -> None:
    ekf_cfg = PendulumEKFConfig() if seed % 2 else PendulumEKFConfig(omega_noise=1e-3)
    pivot, frames = _detections(seed, 1000)
    f = PendulumEKF(pivot, CFG, ekf_cfg)
    s = ScalarPendulumEKF(pivot, CFG, ekf_cfg)
    seen = set()
    n_rel = 0
    for k, (dt, z, r) in enumerate(frames):
        f.predict(dt)
        s.predict(dt)
        if k == 500:  # a mid-run reset, as after a lost track
            f.reset()
            s.reset()
        res = f.update(z, r)
        code = s.update(None if z is None else z.tolist(), r)
        assert code == code_of(res.reason), (k, res, CODE_NAMES[code])
        seen.add(res.reason)
        _assert_close(s, f, k)
        if f.initialized:
            drone = np.array([0.01 * k, 0.3 * math.sin(0.01 * k), -2.5])
            vel = np.array([1.0, 0.1, -0.05])
            want_p, want_v = f.relative_prediction(drone, vel, 3.0)
            got_p, got_v = s.relative(drone.tolist(), vel.tolist(), 3.0)
            np.testing.assert_allclose(got_p, want_p, rtol=0, atol=1e-9)
            np.testing.assert_allclose(got_v, want_v, rtol=0, atol=1e-9)
            n_rel += 1
    # every branch was exercised, and the prediction was compared on most steps
    assert seen >= {"none", "ok", "init", "nonfinite", "gated", "reinit"}
    assert n_rel > 900


def test_copy_is_independent_and_identical() -> None:
    pivot, frames = _detections(7, 200)
    s = ScalarPendulumEKF(pivot, CFG)
    for dt, z, r in frames[:100]:
        s.predict(dt)
        s.update(None if z is None else z.tolist(), r)
    c = s.copy()
    assert c.x == s.x and c.P == s.P and c.rejects == s.rejects
    for dt, z, r in frames[100:]:
        c.predict(dt)
        c.update(None if z is None else z.tolist(), r)
    assert c.x != s.x and c.P != s.P  # the copy moved on, the original did not follow
    s2 = s.copy()
    for dt, z, r in frames[100:]:
        s2.predict(dt)
        s2.update(None if z is None else z.tolist(), r)
    assert s2.x == c.x and s2.P == c.P  # same inputs from the same state: same result


def test_uninitialised_and_bad_inputs() -> None:
    s = ScalarPendulumEKF([10.0, 0.0, -4.0], CFG)
    assert not s.initialized and s.lost
    with pytest.raises(TrackerError):
        s.relative([0.0, 0.0, -2.0], [0.0, 0.0, 0.0], 3.0)
    with pytest.raises(TrackerError):
        s.predict_ahead(1.0)
    assert s.update(None, 3.0) == CODE_NONE
    with pytest.raises(ValueError, match="z_m"):
        s.update([1.0, 2.0], 3.0)
    with pytest.raises(ValueError, match="range_m"):
        s.update([10.0, 0.5, -2.5], -1.0)
    with pytest.raises(ValueError, match="dt_s"):
        s.predict(-0.1)
    with pytest.raises(ValueError, match="pivot_m"):
        ScalarPendulumEKF([0.0, math.nan, 0.0], CFG)
    assert s.update_relative([0.2, 0.5, -0.4], [9.8, 0.0, -2.1]) == code_of("init")
    f = PendulumEKF(np.array([10.0, 0.0, -4.0]), CFG)
    f.update_relative(np.array([0.2, 0.5, -0.4]), np.array([9.8, 0.0, -2.1]))
    np.testing.assert_allclose(s.x, f.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(s.P, f.P, rtol=0, atol=1e-12)

"""BatchedPendulumEKF: n copies of PendulumEKF, to round-off, with BatchedTracker's interface."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.estimator import (
    CODE_GATED,
    CODE_INIT,
    CODE_NONE,
    CODE_NONFINITE,
    CODE_OK,
    CODE_REINIT,
    PendulumEKF,
    PendulumEKFConfig,
    TrackerConfig,
    code_of,
)
from onboard.pendulum_batched import BatchedPendulumEKF

CFG = TrackerConfig(meas_noise_m=0.03, meas_noise_per_m=0.01)


def _truth(t_s: float, pivot: np.ndarray, rod_m: float, amp: float, w: float, ph: float):
    th = amp * math.sin(w * t_s + ph)
    return pivot + rod_m * np.array([0.0, math.sin(th), -math.cos(th)])


def _frames(n: int, steps: int, seed: int):
    """Detections of n swinging gates with dropouts, outliers, NaN/inf rows and partial NaN."""
    rng = np.random.default_rng(seed)
    pivots = np.column_stack([rng.uniform(5, 20, n), rng.uniform(-1, 1, n), rng.uniform(-4, -3, n)])
    rod = rng.uniform(1.2, 2.0, n)
    amp = rng.uniform(0.2, 0.45, n)
    w = rng.uniform(0.45, 0.9, n)
    ph = rng.uniform(0, 2 * math.pi, n)
    frames = []
    for k in range(steps):
        t = k * 0.05
        z = np.array([_truth(t, pivots[i], rod[i], amp[i], w[i], ph[i]) for i in range(n)])
        rng_m = rng.uniform(0.5, 15.0, n)
        z += (0.03 + 0.01 * rng_m)[:, None] * rng.standard_normal((n, 3))
        u = rng.random(n)
        z[u < 0.1] = math.nan  # dropout
        out = (u >= 0.1) & (u < 0.13)
        z[out, 1:] += rng.choice([-1.0, 1.0], (out.sum(), 2)) * 3.0  # outlier (gated)
        z[(u >= 0.13) & (u < 0.14), 2] = math.nan  # partial NaN: refused
        z[(u >= 0.14) & (u < 0.145), 0] = math.inf
        rng_m[(u >= 0.145) & (u < 0.15)] = math.nan  # unknown range with a detection: refused
        if 700 <= k < 710:  # gate 1 "jumps" for a while: gated, then re-initialised
            z[1, 1:] += 3.0
        frames.append((z, rng_m))
    return pivots, frames


def test_agrees_with_pendulum_ekf_over_1000_steps():
    n, steps = 6, 1000
    ekf_cfg = PendulumEKFConfig()
    pivots, frames = _frames(n, steps, seed=3)
    batch = BatchedPendulumEKF(pivots, CFG, ekf_cfg)
    singles = [PendulumEKF(pivots[i], CFG, ekf_cfg) for i in range(n)]
    seen = set()
    v_max = 3.0
    drone = np.zeros((n, 3))
    for k, (z, rng_m) in enumerate(frames):
        if k:
            batch.predict(0.05)
            for f in singles:
                f.predict(0.05)
        if k == 500:  # a mid-run reset of some rows, as the env does at episode ends
            mask = np.arange(n) % 2 == 0
            batch.reset(mask)
            for i in np.flatnonzero(mask):
                singles[i].reset()
        codes = batch.update(z, rng_m)
        for i, f in enumerate(singles):
            zi = None if np.isnan(z[i]).all() else z[i]
            res = f.update(zi, rng_m[i])
            assert codes[i] == code_of(res.reason), (k, i, res)
            seen.add(res.reason)
            if f.initialized:
                np.testing.assert_allclose(batch.x[i], f.x, rtol=0, atol=1e-9)
                np.testing.assert_allclose(batch.P[i], f.P, rtol=0, atol=1e-9)
                assert batch.mahalanobis2[i] == pytest.approx(f.mahalanobis2, rel=1e-9, nan_ok=True)
        assert np.array_equal(batch.initialized, [f.initialized for f in singles])
        assert np.array_equal(batch.time_since_update_s, [f.time_since_update_s for f in singles])
        if batch.initialized.all():
            drone = np.column_stack([np.full(n, k * 0.01), np.zeros(n), np.full(n, -2.5)])
            vel = np.tile([1.0, 0.1, 0.0], (n, 1))
            rp, rv = batch.relative_prediction(drone, vel, v_max)
            for i, f in enumerate(singles):
                srp, srv = f.relative_prediction(drone[i], vel[i], v_max)
                np.testing.assert_allclose(rp[i], srp, rtol=0, atol=1e-9)
                np.testing.assert_allclose(rv[i], srv, rtol=0, atol=1e-9)
    assert seen >= {"none", "ok", "init", "nonfinite", "gated", "reinit"}


def test_converges_to_the_swing_and_predicts_ahead():
    pivot = np.array([8.0, 0.0, -4.0])
    rod, amp, w, ph = 1.6, 0.4, 0.7, 0.3
    f = BatchedPendulumEKF(pivot[None, :], CFG)
    rng = np.random.default_rng(0)
    for k in range(400):
        if k:
            f.predict(0.05)
        z = _truth(k * 0.05, pivot, rod, amp, w, ph) + 0.05 * rng.standard_normal(3)
        f.update(z[None, :], np.array([4.0]))
    assert f.x[0, 2] == pytest.approx(w, abs=0.03)
    assert f.x[0, 3] == pytest.approx(rod, abs=0.05)
    t_now = 399 * 0.05
    for tau in (0.5, 1.5, 2.7):
        pos, vel = f.predict_ahead(np.array([tau]))
        true = _truth(t_now + tau, pivot, rod, amp, w, ph)
        assert pos[0, 0] == pivot[0]  # a gate's x is its pivot's
        assert np.linalg.norm(pos[0] - true) < 0.15
        assert np.all(np.isfinite(vel))
    before = f.x.copy(), f.P.copy()
    f.predict_ahead(np.array([1.0]))
    assert np.array_equal(f.x, before[0]) and np.array_equal(f.P, before[1])


def test_codes_and_uninitialised_rows():
    piv = np.tile([8.0, 0.0, -4.0], (4, 1))
    f = BatchedPendulumEKF(piv, CFG)
    z = np.array([[8.0, 0.3, -2.4], [np.nan] * 3, [8.0, np.nan, -2.4], [8.0, 0.0, -2.5]])
    codes = f.update(z, np.array([5.0, 5.0, 5.0, np.inf]))
    assert list(codes) == [CODE_INIT, CODE_NONE, CODE_NONFINITE, CODE_NONFINITE]
    assert list(f.initialized) == [True, False, False, False]
    pos, vel = f.predict_ahead(1.0)
    assert np.all(np.isfinite(pos[0])) and np.all(np.isnan(pos[1:])) and np.all(np.isnan(vel[1:]))
    rp, _ = f.relative_prediction(np.zeros((4, 3)), np.zeros((4, 3)), 3.0)
    assert np.all(np.isfinite(rp[0])) and np.all(np.isnan(rp[1:]))
    # A far outlier is gated max_consecutive_rejects times, then the track restarts from it.
    f.predict(0.05)
    far = np.tile([8.0, 1.5, -3.0], (4, 1))
    far[1:] = math.nan
    for _ in range(CFG.max_consecutive_rejects):
        assert f.update(far, np.full(4, 5.0))[0] == CODE_GATED
    assert f.update(far, np.full(4, 5.0))[0] == CODE_REINIT
    assert f.update(far, np.full(4, 5.0))[0] == CODE_OK
    with pytest.raises(ValueError, match="range_m"):
        f.update(far, np.full(4, -1.0))


def test_reset_moves_pivots_only_in_the_mask():
    f = BatchedPendulumEKF(np.zeros((3, 3)), CFG)
    f.update(np.tile([0.0, 0.0, 1.5], (3, 1)), np.ones(3))
    mask = np.array([False, True, False])
    f.reset(mask, pivots_m=np.array([16.0, 0.0, -4.0]))
    assert np.array_equal(f.pivot_m[1], [16.0, 0.0, -4.0])
    assert np.array_equal(f.pivot_m[0], [0.0, 0.0, 0.0])
    assert list(f.initialized) == [True, False, True]
    assert math.isinf(f.time_since_update_s[1]) and f.time_since_update_s[0] == 0.0


@pytest.mark.parametrize(
    ("pivots", "kwargs", "match"),
    [
        (np.zeros((2, 2)), {}, "pivots_m"),
        (np.full((2, 3), np.nan), {}, "pivots_m"),
        (np.zeros((2, 3)), {"cfg": TrackerConfig(dims=2)}, "dims"),
    ],
)
def test_rejects_bad_construction(pivots, kwargs, match):
    with pytest.raises(ValueError, match=match):
        BatchedPendulumEKF(pivots, **kwargs)

"""BatchedPendulumEKF on its own (its equality with the filterpy PendulumEKF:
test_estimator_equivalence.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.estimation import config as est
from onboard.estimation import BatchedPendulumEKF, TrackerConfig

CFG = TrackerConfig(meas_noise_m=0.03, meas_noise_per_m=0.01)


def _truth(t_s: float, pivot: np.ndarray, rod_m: float, amp: float, w: float, ph: float):
    th = amp * math.sin(w * t_s + ph)
    return pivot + rod_m * np.array([0.0, math.sin(th), -math.cos(th)])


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
    assert list(codes) == [est.CODE_INIT, est.CODE_NONE, est.CODE_NONFINITE, est.CODE_NONFINITE]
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
        assert f.update(far, np.full(4, 5.0))[0] == est.CODE_GATED
    assert f.update(far, np.full(4, 5.0))[0] == est.CODE_REINIT
    assert f.update(far, np.full(4, 5.0))[0] == est.CODE_OK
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

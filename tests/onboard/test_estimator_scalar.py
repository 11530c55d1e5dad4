"""ScalarCVTracker (plain floats, the daemon's per-tick path) against BatchedTracker, bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.estimator import (
    CODE_GATED,
    CODE_INIT,
    CODE_NONFINITE,
    CODE_OK,
    CODE_REINIT,
    BatchedTracker,
    ScalarCVTracker,
    TrackerConfig,
)


def _frame(rng: np.random.Generator, truth: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    z = truth + 0.05 * rng.standard_normal((n, 3))
    r = rng.uniform(0.5, 20.0, n)
    for i in range(n):
        u = rng.uniform()
        if u < 0.15:
            z[i] = math.nan  # no detection
        elif u < 0.2:
            z[i] += rng.normal(0.0, 5.0, 3)  # outlier: gated, then re-initialised
        elif u < 0.22:
            z[i, rng.integers(3)] = math.nan  # partly NaN: refused
        elif u < 0.24:
            r[i] = math.inf
        elif u < 0.25:
            z[i, 0] = math.inf
    return z, r


def _assert_same(b: BatchedTracker, s: list[ScalarCVTracker]) -> None:
    for i, tr in enumerate(s):
        assert tr.initialized == bool(b.initialized[i])
        assert tr.time_since_update_s == b.time_since_update_s[i]
        assert tr.rejects == b.rejects[i]
        assert tr.last_accepted == bool(b.last_accepted[i])
        assert np.array_equal(tr.mahalanobis2, b.mahalanobis2[i], equal_nan=True)
        if tr.initialized:  # the batched form propagates P of unstarted rows, unused
            for name in ("p", "v", "ppp", "ppv", "pvv"):
                assert getattr(tr, name) == getattr(b, name)[i].tolist(), name


@pytest.mark.parametrize("dims", [2, 3])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_scalar_tracker_is_bit_identical_to_the_batched_one(dims: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    cfg = TrackerConfig(dims=dims, accel_noise_m_s2=[0.03, 1.5, 0.0][seed],
                        meas_noise_per_m=0.02, max_consecutive_rejects=2)
    n = 4
    b = BatchedTracker(n, cfg)
    s = [ScalarCVTracker(cfg) for _ in range(n)]
    seen = set()
    t = 0.0
    for _ in range(600):
        dt = float(rng.choice([0.0, 0.05, rng.uniform(0.001, 0.3)]))
        t += dt
        b.predict(dt)
        for tr in s:
            tr.predict(dt)
        truth = np.array([[8.0 * (i + 1), math.sin(0.7 * t + i), -2.5 + 0.3 * math.cos(t)]
                          for i in range(n)])
        z, r = _frame(rng, truth, n)
        codes = b.update(z, r)
        got = [tr.update(tuple(z[i]), float(r[i])) for i, tr in enumerate(s)]
        assert got == codes.tolist()
        seen.update(got)
        _assert_same(b, s)
    # the sequence exercised every branch (and the batched fast path: all rows live and ok)
    assert {CODE_OK, CODE_INIT, CODE_NONFINITE, CODE_GATED, CODE_REINIT} <= seen


def test_scalar_tracker_refuses_bad_input_like_the_batched_one() -> None:
    tr = ScalarCVTracker()
    with pytest.raises(ValueError, match="range_m"):
        tr.update((8.0, 0.0, -2.5), -1.0)
    with pytest.raises(ValueError, match="dt_s"):
        tr.predict(-0.1)
    assert not tr.initialized
    tr.update((8.0, 0.0, -2.5), 8.0)
    tr.predict(0.5)
    assert tr.time_since_update_s == 0.5 and tr.p == [8.0, 0.0, -2.5]
    tr.reset()
    assert not tr.initialized and tr.time_since_update_s == math.inf

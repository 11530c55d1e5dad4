"""Each batched (training) form equals its filterpy (on-board) form to 1e-12 over 1000 randomised
steps, with dropouts, outliers, non-finite detections, gating, re-initialisation and resets, and
every status code occurs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard.estimation import (
    CODE_NAMES,
    BatchedPendulumEKF,
    BatchedTracker,
    CVTracker,
    PendulumEKF,
    PendulumEKFConfig,
    TrackerConfig,
)

TOL = 1e-12
N = 5


def _close(got, want, what: str, step: int) -> None:
    np.testing.assert_allclose(got, want, rtol=TOL, atol=TOL, err_msg=f"{what} at step {step}")


def _frame(rng: np.random.Generator, truth: np.ndarray, drone: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray]:
    """One frame of detections (n, 3) and ranges (n,) around ``truth`` (n, 3): mostly good,
    with dropouts (all-NaN rows), outliers, partly NaN rows, inf values and NaN ranges."""
    rng_m = np.linalg.norm(truth - drone, axis=1)
    z = truth + (0.03 + 0.01 * rng_m)[:, None] * rng.standard_normal(truth.shape)
    u = rng.uniform(size=truth.shape[0])
    z[u < 0.15] = math.nan  # dropout
    out = (u >= 0.15) & (u < 0.22)
    z[out] += rng.normal(0.0, 3.0, (int(out.sum()), 3))  # outlier
    z[(u >= 0.22) & (u < 0.24), 1] = math.nan  # partly NaN
    z[(u >= 0.24) & (u < 0.25), 2] = math.inf
    rng_m[(u >= 0.25) & (u < 0.26)] = math.nan
    return z, rng_m


def _step_dt(rng: np.random.Generator) -> float:
    return 0.0 if rng.uniform() < 0.02 else float(rng.uniform(0.02, 0.12))


def _check_status(batched, singles, codes: np.ndarray, got: list[int], k: int) -> None:
    assert codes.tolist() == got, k
    for i, s in enumerate(singles):
        assert s.initialized == batched.initialized[i], k
        assert s.time_since_update_s == batched.time_since_update_s[i], k
        assert (s.coasting, s.lost) == (batched.coasting[i], batched.lost[i]), k
        assert s.rejects == batched.rejects[i], k
        m2 = batched.mahalanobis2[i]
        assert math.isnan(s.mahalanobis2) == math.isnan(m2), k
        if not math.isnan(m2):
            _close(s.mahalanobis2, m2, "mahalanobis2", k)


def _check_state(batched, singles, rng: np.random.Generator, k: int,
                 drone: np.ndarray | None = None) -> None:
    """x, P, the prediction at t + tau and the relative prediction of every filter."""
    _close([s.x for s in singles], batched.x, "x", k)
    _close([s.P for s in singles], batched.P, "P", k)
    live = [i for i, s in enumerate(singles) if s.initialized]
    if not live:
        return
    tau = rng.uniform(0.0, 3.0, N)
    drone = rng.normal(size=3) if drone is None else drone
    dvel = rng.normal(size=3)
    ahead = [singles[i].predict_ahead(tau[i]) for i in live]
    bp, bv = batched.predict_ahead(tau)
    _close([a[0] for a in ahead], bp[live], "predict_ahead pos", k)
    _close([a[1] for a in ahead], bv[live], "predict_ahead vel", k)
    rel = [singles[i].relative_prediction(drone, dvel, 3.0) for i in live]
    brp, brv = batched.relative_prediction(np.tile(drone, (N, 1)), np.tile(dvel, (N, 1)), 3.0)
    _close([r[0] for r in rel], brp[live], "relative_prediction pos", k)
    _close([r[1] for r in rel], brv[live], "relative_prediction vel", k)


def _run_side_by_side(batched, singles, rng: np.random.Generator, truth, drone: np.ndarray,
                      fixed_drone: bool, tweak=None) -> set[int]:
    """1000 randomised steps of the batched form and its filterpy filters, fed the same frames
    (``truth(t)`` the centres, ``tweak(z)`` may edit a frame), compared after every update;
    now and then one filter restarts, as the env does at an episode's end. -> the codes seen."""
    seen: set[int] = set()
    t = 0.0
    for k in range(1000):
        dt = _step_dt(rng)
        t += dt
        batched.predict(dt)
        for s in singles:
            s.predict(dt)
        z, r = _frame(rng, truth(t), drone)
        if tweak is not None:
            tweak(z)
        codes = batched.update(z, r)
        got = [s.update(z[i], r[i]) for i, s in enumerate(singles)]
        seen.update(got)
        _check_status(batched, singles, codes, got, k)
        _check_state(batched, singles, rng, k, drone if fixed_drone else None)
        if rng.uniform() < 0.01:
            i = int(rng.integers(N))
            batched.reset(np.arange(N) == i)
            singles[i].reset()
    return seen


@pytest.mark.parametrize("dims", [2, 3])
def test_batched_cv_equals_filterpy_cv(dims: int) -> None:
    rng = np.random.default_rng(11 + dims)
    cfg = TrackerConfig(dims=dims, max_consecutive_rejects=2, accel_noise_m_s2=0.5)
    centre = rng.normal(size=(N, 3)) * 4.0
    vel = rng.normal(size=(N, 3)) * 0.5

    def truth(t: float) -> np.ndarray:
        jump = rng.uniform(size=N) < 0.01  # the gate really moved: gated, then re-initialised
        centre[jump] += rng.normal(0.0, 5.0, (int(jump.sum()), 3))
        return centre + t * vel

    def tweak(z: np.ndarray) -> None:
        if dims == 2:
            z[:, 2] = 0.0 if rng.uniform() < 0.5 else z[:, 2]  # extra columns are ignored

    seen = _run_side_by_side(BatchedTracker(N, cfg), [CVTracker(cfg) for _ in range(N)], rng,
                             truth, np.zeros(3), fixed_drone=False, tweak=tweak)
    assert {CODE_NAMES[c] for c in seen} == set(CODE_NAMES)


def _swing(pivots: np.ndarray, rods: np.ndarray, amp: np.ndarray, w: np.ndarray, t: float
           ) -> np.ndarray:
    th = amp * np.sin(w * t)
    c = pivots.copy()
    c[:, 1] += rods * np.sin(th)
    c[:, 2] -= rods * np.cos(th)
    return c


def test_batched_pendulum_ekf_equals_filterpy_ekf() -> None:
    rng = np.random.default_rng(5)
    cfg = TrackerConfig(max_consecutive_rejects=2)
    ekf_cfg = PendulumEKFConfig(omega_noise=1e-3)
    pivots = np.column_stack([np.arange(N) * 4.0 + 8.0, rng.uniform(-1, 1, N), np.full(N, -4.0)])
    rods = rng.uniform(1.2, 1.8, N)
    amp = rng.uniform(0.1, 0.45, N)
    w = rng.uniform(0.5, 0.9, N)

    def truth(t: float) -> np.ndarray:
        jump = rng.uniform(size=N) < 0.01  # the swing changed: gated, then re-initialised
        amp[jump] = rng.uniform(0.1, 0.45, int(jump.sum()))
        w[jump] = rng.uniform(0.5, 0.9, int(jump.sum()))
        return _swing(pivots, rods, amp, w, t)

    batched = BatchedPendulumEKF(pivots, cfg, ekf_cfg)
    singles = [PendulumEKF(pivots[i], cfg, ekf_cfg) for i in range(N)]
    seen = _run_side_by_side(batched, singles, rng, truth, np.array([0.0, 0.0, -2.5]),
                             fixed_drone=True)
    assert {CODE_NAMES[c] for c in seen} == set(CODE_NAMES)

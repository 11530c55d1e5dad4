"""The constant-velocity (CV) gate filter, in its two forms: on board (filterpy) and batched (numpy).

Frame. Everything here lives in the world frame, the NED course frame of :mod:`onboard.course`
(x north along the course, y east, z down). The 2D envs track (x, y) only (``dims=2``).

Model, the thesis' Kalman filter. A CV model per axis: state x = [p (dims), v (dims)],

    F = [[1, dt], [0, 1]],   Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]   (continuous white-noise
    acceleration of spectral density q = ``accel_noise_m_s2``, per axis),
    H picks the positions,   R = (s0 + k range)^2 I   (the detector gets worse with distance).

:class:`CVTracker` is that filter on ``filterpy.kalman.KalmanFilter`` (one per gate, on board),
with the track management of :class:`onboard.estimation.tracker.FilterpyTrack`.

Why the batched form is exact. F and Q are block-diagonal per axis (the same 2x2 blocks on
every axis), H selects the positions and R is isotropic, and the track starts with a
block-diagonal P (position variance R, velocity variance ``init_vel_std_m_s^2``, no cross-axis
terms). Predict (F P F' + Q) and update (S = H P H' + R, K = P H' S^-1, Joseph-form P) then
never create a cross-axis term: every product involves a zero block, and S is diagonal, so S^-1
is the per-axis reciprocal. The 6x6 (or 4x4) filter is therefore exactly ``dims`` independent
2-state filters, and each of those needs only three numbers of P (pp, pv, vv).
:class:`BatchedTracker` stores those as (n, dims) arrays and does the 2x2 algebra elementwise: no
matmul, no inverse, one pass over contiguous arrays for all N filters. It equals
:class:`CVTracker` to round-off (tests/onboard/test_estimator_equivalence.py); its Mahalanobis
distance is the sum over axes of y_i^2 / S_i.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from filterpy.kalman import KalmanFilter

from onboard.contract import time_to_reach_s
from onboard.estimation import config as est
from onboard.estimation.config import TrackerConfig, check_dt
from onboard.estimation.tracker import BatchedTrackStatus, FilterpyTrack


@functools.lru_cache(maxsize=4)
def _cv_basis(dims: int) -> np.ndarray:
    """(5, 2 * (2 dims)^2): F and Q of the CV model are [1, dt, c_pp, c_pv, c_vv] times this
    (0/1 patterns; a product with 0 or 1 and a sum with 0 are exact)."""
    eye, zero = np.eye(dims), np.zeros((dims, dims))
    big = np.zeros((2 * dims, 2 * dims))
    rows = [
        (np.block([[eye, zero], [zero, eye]]), big),  # 1: F's identity
        (np.block([[zero, eye], [zero, zero]]), big),  # dt: F's position-velocity block
        (big, np.block([[eye, zero], [zero, zero]])),  # c_pp: Q's position block
        (big, np.block([[zero, eye], [eye, zero]])),  # c_pv: Q's cross blocks
        (big, np.block([[zero, zero], [zero, eye]])),  # c_vv: Q's velocity block
    ]
    return np.array([np.stack(r).reshape(-1) for r in rows])


@functools.lru_cache(maxsize=16)
def _cv_blocks(dims: int, q: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """F and Q of the CV model over dt, in one small matrix product (a new dt every step: real
    frames' capture times). Cached too: the pipeline predicts every gate by the same dt, and
    filterpy only reads F and Q (callers must not write into them either). The entries are
    exactly the batched form's scalars (``q * dt**3 / 3.0`` etc.)."""
    coeffs = np.array([1.0, dt, q * dt**3 / 3.0, q * dt**2 / 2.0, q * dt])
    f, qq = (coeffs @ _cv_basis(dims)).reshape(2, 2 * dims, 2 * dims)
    return f, qq


def _diagonal_inverse(s: np.ndarray) -> np.ndarray:
    return np.diag(1.0 / s.diagonal())


class CVTracker(FilterpyTrack):
    """One gate, CV model, on ``filterpy.kalman.KalmanFilter``. State x = [p (dims), v (dims)]."""

    def __init__(self, cfg: TrackerConfig | None = None) -> None:
        self.cfg = cfg or TrackerConfig()
        d = self.z_len = self.cfg.dims
        self.gate = self.cfg.gate
        self._kf = KalmanFilter(dim_x=2 * d, dim_z=d)
        self._kf.H = np.hstack([np.eye(d), np.zeros((d, d))])
        # filterpy's documented hook for the inverse of S, which is exactly diagonal here (module
        # docstring): its reciprocals, what LAPACK's inverse gives for it, at less cost.
        self._kf.inv = _diagonal_inverse
        self._eye_z = np.eye(d)
        self.reset()

    def reset(self) -> None:
        d = self.cfg.dims
        self._kf.x = np.zeros(2 * d)
        self._kf.P = np.eye(2 * d)
        self._reset_status()

    def _start(self, z: list[float], r_var: float) -> None:
        d = self.cfg.dims
        self._kf.x = np.array(z + [0.0] * d)
        self._kf.P = np.diag([r_var] * d + [self.cfg.init_vel_std_m_s**2] * d)
        self._started()

    def _propagate(self, dt: float) -> None:
        f, q = _cv_blocks(self.cfg.dims, self.cfg.accel_noise_m_s2, dt)
        self._kf.predict(F=f, Q=q)

    def _mahalanobis2(self, z: list[float], r_var: float) -> float:
        # S = P[:d, :d] + R is diagonal (module docstring), so y' S^-1 y is a sum over axes.
        x = self._kf.x.tolist()
        p = self._kf.P.diagonal().tolist()
        m2 = 0.0
        for i in range(self.cfg.dims):
            y = z[i] - x[i]
            m2 += y * y / (p[i] + r_var)
        return m2

    def _fuse(self, z: list[float], r_var: float) -> None:
        kf = self._kf
        # H given explicitly: filterpy then takes z as it is (already (dims,), like x) instead
        # of passing it through reshape_z.
        kf.update(np.array(z), R=self._eye_z * r_var, H=kf.H)

    def _now(self) -> list[float]:
        return self._kf.x.tolist()[: self.cfg.dims]

    def _ahead(self, tau_s: float) -> tuple[list[float], list[float]]:
        d = self.cfg.dims
        x = self._kf.x.tolist()
        return [x[i] + tau_s * x[d + i] for i in range(d)], x[d:]

    @property
    def velocity_m_s(self) -> np.ndarray:
        return self._kf.x[self.cfg.dims :].copy()


class BatchedTracker(BatchedTrackStatus):
    """N independent CVTrackers in numpy (the thesis' "SIMD" Kalman filter), for vector envs
    (N = envs x gates). Per axis only pp, pv, vv of P are stored (see the module docstring).
    Treat the state arrays as read-only; restart filters with :meth:`reset` (it keeps the
    count of live filters that selects the fast update path)."""

    def __init__(self, n: int, cfg: TrackerConfig | None = None) -> None:
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
            raise ValueError(f"n: must be an int >= 1, got {n!r}")
        self.cfg = cfg or TrackerConfig()
        self.n = int(n)
        d = self.cfg.dims
        self.p = np.zeros((self.n, d))
        self.v = np.zeros((self.n, d))
        self.ppp = np.ones((self.n, d))
        self.ppv = np.zeros((self.n, d))
        self.pvv = np.ones((self.n, d))
        self._new_status()
        self.reset()

    @property
    def x(self) -> np.ndarray:
        return np.concatenate([self.p, self.v], axis=1)

    @property
    def P(self) -> np.ndarray:
        d = self.cfg.dims
        out = np.zeros((self.n, 2 * d, 2 * d))
        idx = np.arange(d)
        out[:, idx, idx] = self.ppp
        out[:, idx, idx + d] = self.ppv
        out[:, idx + d, idx] = self.ppv
        out[:, idx + d, idx + d] = self.pvv
        # Uninitialised rows are propagated unmasked (cheaper); report them as the single
        # tracker does, the identity placeholder that initialisation overwrites.
        out[~self.initialized] = np.eye(2 * d)
        return out

    def reset(self, mask: np.ndarray | None = None) -> None:
        m = slice(None) if mask is None else np.asarray(mask, dtype=bool)
        self.p[m] = 0.0
        self.v[m] = 0.0
        self.ppp[m] = 1.0
        self.ppv[m] = 0.0
        self.pvv[m] = 1.0
        self._reset_status(m)
        self._n_live = int(self.initialized.sum())

    def predict(self, dt_s: float) -> None:
        dt = check_dt(dt_s)
        q = self.cfg.accel_noise_m_s2
        self.time_since_update_s += dt
        # Uninitialised rows evolve too (cheaper than masking); init overwrites them anyway.
        self.p += dt * self.v
        self.ppp += 2.0 * dt * self.ppv + dt * dt * self.pvv + q * dt**3 / 3.0
        self.ppv += dt * self.pvv + q * dt**2 / 2.0
        self.pvv += q * dt

    def _start(self, rows: np.ndarray, z: np.ndarray, r_var: np.ndarray) -> None:
        self.p[rows] = z[rows]
        self.v[rows] = 0.0
        self.ppp[rows] = r_var[rows, None]
        self.ppv[rows] = 0.0
        self.pvv[rows] = self.cfg.init_vel_std_m_s**2
        self._started(rows)
        self._n_live = int(self.initialized.sum())

    def update(self, z_m: np.ndarray, range_m: np.ndarray) -> np.ndarray:
        """Fuse one frame: ``z_m`` (n, dims) world frame (extra columns ignored), an all-NaN row
        = no detection; ``range_m`` (n,). Returns the (n,) int8 ``CODE_*`` of every filter."""
        d = self.cfg.dims
        z = np.asarray(z_m, dtype=np.float64).reshape(self.n, -1)[:, :d]
        rng = self._per_row(range_m)
        # Fast path, the usual frame: every filter live with a finite detection inside its gate.
        # Same arithmetic as the general path, without masks. One finite sum stands in for the
        # elementwise checks (NaN and inf propagate; a sum that overflows merely takes the
        # general path, which checks element by element).
        if self._n_live == self.n and math.isfinite(z.sum() + rng.sum()) and rng.min() >= 0.0:
            r_col = self.cfg.meas_var_m2(rng)[:, None]
            y = z - self.p
            s = self.ppp + r_col
            m2 = np.sum(y * y / s, axis=1)
            if m2.max() <= self.cfg.gate:
                self.mahalanobis2[:] = m2
                self._kalman_step(y, s, r_col, None)
                self._accepted(slice(None))
                return np.full(self.n, est.CODE_OK, dtype=np.int8)
        self.last_accepted[:] = False
        return self._update_general(z, rng)

    def _kalman_step(
        self, y: np.ndarray, s: np.ndarray, r_col: np.ndarray, ok: np.ndarray | None
    ) -> None:
        """Per axis: K = (pp, pv) / S, x += K y, P -= K (pp, pv) (equal to the Joseph form for
        the optimal gain). ``ok`` (n,) selects the rows that take the update; None = all."""
        kp = self.ppp / s
        kv = self.ppv / s
        rs = r_col / s
        if ok is None:
            self.p += kp * y
            self.v += kv * y
            self.pvv -= kv * self.ppv
            self.ppv *= rs
            self.ppp *= rs
            return
        okc = ok[:, None]
        self.p = np.where(okc, self.p + kp * y, self.p)
        self.v = np.where(okc, self.v + kv * y, self.v)
        self.pvv = np.where(okc, self.pvv - kv * self.ppv, self.pvv)
        self.ppv = np.where(okc, self.ppv * rs, self.ppv)
        self.ppp = np.where(okc, self.ppp * rs, self.ppp)

    def _update_general(self, z: np.ndarray, rng: np.ndarray) -> np.ndarray:
        codes, finite, r_var = self._screen(z, rng)
        zs = np.where(finite[:, None], z, 0.0)
        init = finite & ~self.initialized
        live = finite & self.initialized
        if not live.any():  # e.g. a vector env's reset frame: only fresh tracks can start
            none = np.zeros(self.n, dtype=bool)
            return self._conclude(codes, init, (none, none, none), zs, r_var)
        y = zs - self.p
        s = self.ppp + r_var[:, None]
        masks = self._gate(live, np.sum(y * y / s, axis=1), self.cfg.gate)
        self._kalman_step(y, s, r_var[:, None], masks[0])
        return self._conclude(codes, init, masks, zs, r_var)

    def predict_ahead(self, tau_s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """(pos, vel), (n, dims) each, at t + tau (scalar or (n,)); the state is not touched.
        Rows never initialised are NaN."""
        tau = self._per_row(tau_s)
        pos, vel = self._blank_uninitialised(self.p + tau[:, None] * self.v, self.v.copy())
        return pos, vel

    def relative_prediction(
        self, drone_pos_m: np.ndarray, drone_vel_m_s: np.ndarray, v_max_m_s: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """(rel_pos (n, 3), rel_vel (n, 3)) as :meth:`CVTracker.relative_prediction`; rows of
        filters that never had a detection are NaN (check ``initialized``, use a fallback)."""
        d = self.cfg.dims
        drone, dvel = self._drone_rows(drone_pos_m, drone_vel_m_s)
        tau = time_to_reach_s(np.linalg.norm(self.p - drone[:, :d], axis=1), v_max_m_s)
        pos, vel = self.predict_ahead(tau)
        rel_pos = np.zeros((self.n, 3))
        rel_vel = np.zeros((self.n, 3))
        rel_pos[:, :d] = pos - drone[:, :d]
        rel_vel[:, :d] = vel - dvel[:, :d]
        rel_pos, rel_vel = self._blank_uninitialised(rel_pos, rel_vel)
        return rel_pos, rel_vel

"""Gate trackers: a Kalman filter per gate, single (filterpy) and batched (numpy), and a pendulum EKF.

Frame. Everything here lives in the world frame, the NED course frame of :mod:`onboard.course`
(x north along the course, y east, z down). Detections arrive in that frame (``update``) or as a
camera-derived offset from the drone already rotated into it (``update_relative``: z = drone + rel,
range = |rel|). The 2D envs track (x, y) only (``dims=2``); z components are then reported as 0.

Model (``GateTracker``, ``BatchedTracker``). A constant-velocity (CV) model per axis, the thesis'
Kalman filter: state x = [p (dims), v (dims)],

    F = [[1, dt], [0, 1]],   Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]   (continuous white-noise
    acceleration of spectral density q = ``accel_noise_m_s2``, per axis),
    H picks the positions,   R = (s0 + k range)^2 I   (the detector gets worse with distance).

A measurement is gated on its squared Mahalanobis distance y' S^-1 y against the chi-square
quantile; ``max_consecutive_rejects`` gated measurements in a row are tolerated, the next one
re-initialises the track from the measurement (the gate really did jump: a new lock, a mis-ordered
gate, or a long dropout). Non-finite measurements are refused and leave the state untouched.

Why the batched form is exact. F and Q are block-diagonal per axis (the same 2x2 blocks on
every axis), H selects the positions and R is isotropic, and the track starts with a
block-diagonal P (position variance R, velocity variance ``init_vel_std_m_s^2``, no cross-axis
terms). Predict (F P F' + Q) and update (S = H P H' + R, K = P H' S^-1, Joseph-form P) then
never create a cross-axis term: every product involves a zero block, and S is diagonal, so S^-1
is the per-axis reciprocal. The 6x6 (or 4x4) filter is therefore exactly ``dims`` independent
2-state filters, and each of those needs only three numbers of P (pp, pv, vv). ``BatchedTracker``
stores those as (n, dims) arrays and does the 2x2 algebra elementwise: no matmul, no inverse, one
pass over contiguous arrays for all N filters (~0.05 us per filter at N = 1024 vs ~25 us for
filterpy). It agrees with the filterpy tracker to round-off (tested to 1e-9 over 1000 steps with
dropouts, outliers and NaNs); the Mahalanobis distance is the sum over axes of y_i^2 / S_i.

``PendulumEKF`` is the thesis' EKF chapter: with the pivot known, the gate centre is
c = pivot + L (0, sin th, -cos th) with th'' = -w^2 th; the state [th, th_dot, w, L] is propagated
with the exact harmonic-oscillator transition and the (y, z) measurement is linearised to first
order. It predicts far better than CV over a long horizon once w has converged.

Tuning. A fast CV filter (q = 1.5, initial velocity std 1.5 m/s, ``FAST_CV``) follows
manoeuvres, but on the default course's pendulum gates with tau up to 2.7 s its noisy velocity makes
the prediction at t + tau worse than the raw detection. The defaults (q = 0.03, 0.05 m/s) are the CV
setting that beats the raw detection there (``python -m tests.benchmarks.tracker_throughput --rmse``);
the pendulum EKF beats both by far once it has seen a swing.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
from filterpy.kalman import KalmanFilter

from onboard.contract import time_to_reach_s

logger = logging.getLogger(__name__)

#: chi-square 0.999 quantiles by degrees of freedom (scipy is not an onboard dependency).
CHI2_999 = {1: 10.827566170662733, 2: 13.815510557964274, 3: 16.266236196238125}

# Codes returned by BatchedTracker.update (int8), one per filter.
CODE_NONE = 0  # no detection this frame (an all-NaN row)
CODE_OK = 1  # accepted
CODE_INIT = 2  # first finite measurement: the track starts here
CODE_NONFINITE = 3  # inf, or a partly NaN row: refused, state untouched
CODE_GATED = 4  # outside the Mahalanobis gate: refused, state untouched
CODE_REINIT = 5  # one gated measurement too many: track restarted from it
CODE_NAMES = ("none", "ok", "init", "nonfinite", "gated", "reinit")
_CODE_BY_NAME = {name: i for i, name in enumerate(CODE_NAMES)}


class TrackerError(RuntimeError):
    """A tracker was asked for something it cannot give (e.g. a prediction before any detection)."""


def _check_positive(name: str, value: float, hi: float = math.inf, allow_zero: bool = False) -> None:
    ok = math.isfinite(value) and (value >= 0.0 if allow_zero else value > 0.0) and value <= hi
    if not ok:
        lo = "[0" if allow_zero else "(0"
        raise ValueError(f"{name}: must be in {lo}, {hi}], got {value!r}")


@dataclass(frozen=True)
class TrackerConfig:
    """Noise and track-management settings shared by every tracker kind."""

    dims: int = 3  # 2 or 3 spatial axes tracked (2D envs use 2: x, y)
    # q and the initial velocity std are tuned for the default course's swinging gates (see
    # "Tuning" above): a slow, almost position-only smoother predicts best at t + tau there.
    accel_noise_m_s2: float = 0.03  # white-noise acceleration intensity q of the CV model
    meas_noise_m: float = 0.03  # measurement 1-sigma at zero range
    meas_noise_per_m: float = 0.01  # sigma growth per metre of range: R = (s0 + k range)^2 I
    init_vel_std_m_s: float = 0.05  # initial velocity std when a track starts
    gate_chi2: float | None = None  # Mahalanobis^2 gate; None -> chi2 0.999 quantile, dims dof
    max_consecutive_rejects: int = 5  # gated rejects tolerated in a row; the next one re-inits
    max_coast_s: float = 1.0  # time since the last accepted update after which a track is lost

    def __post_init__(self) -> None:
        if self.dims not in (2, 3) or isinstance(self.dims, bool):
            raise ValueError(f"dims: must be 2 or 3, got {self.dims!r}")
        _check_positive("accel_noise_m_s2", self.accel_noise_m_s2, hi=1e3, allow_zero=True)
        _check_positive("meas_noise_m", self.meas_noise_m, hi=100.0)
        _check_positive("meas_noise_per_m", self.meas_noise_per_m, hi=10.0, allow_zero=True)
        _check_positive("init_vel_std_m_s", self.init_vel_std_m_s, hi=1e3)
        if self.gate_chi2 is not None:
            _check_positive("gate_chi2", self.gate_chi2, hi=1e6)
        m = self.max_consecutive_rejects
        if isinstance(m, bool) or not isinstance(m, int) or not 0 <= m <= 1000:
            raise ValueError(f"max_consecutive_rejects: must be an int in [0, 1000], got {m!r}")
        _check_positive("max_coast_s", self.max_coast_s, hi=1e4)

    @property
    def gate(self) -> float:
        """The Mahalanobis^2 threshold actually used."""
        return CHI2_999[self.dims] if self.gate_chi2 is None else float(self.gate_chi2)

    def meas_var_m2(self, range_m: float | np.ndarray) -> float | np.ndarray:
        """Per-axis measurement variance at a range."""
        return (self.meas_noise_m + self.meas_noise_per_m * range_m) ** 2


class UpdateResult(NamedTuple):
    accepted: bool
    reason: str  # "ok", "init", "none", "nonfinite", "gated", "reinit"
    mahalanobis2: float  # nan when not computed


def _check_dt(dt_s: float) -> float:
    dt = float(dt_s)
    if not math.isfinite(dt) or dt < 0.0:
        raise ValueError(f"dt_s: must be finite and >= 0, got {dt_s!r}")
    return dt


def _check_range(range_m: float | None) -> float:
    """None means "unknown": the zero-range noise is used."""
    if range_m is None:
        return 0.0
    r = float(range_m)
    if math.isnan(r) or r < 0.0:
        raise ValueError(f"range_m: must be >= 0, got {range_m!r}")
    return r


def _cv_blocks(dims: int, dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
    eye = np.eye(dims)
    f = np.block([[eye, dt * eye], [np.zeros((dims, dims)), eye]])
    qq = q * np.block(
        [[dt**3 / 3.0 * eye, dt**2 / 2.0 * eye], [dt**2 / 2.0 * eye, dt * eye]]
    )
    return f, qq


class GateTracker:
    """One gate, constant-velocity model in the world (NED course) frame, on filterpy's
    KalmanFilter. State x = [p (dims), v (dims)]."""

    def __init__(self, cfg: TrackerConfig | None = None) -> None:
        self.cfg = cfg or TrackerConfig()
        d = self.cfg.dims
        self._kf = KalmanFilter(dim_x=2 * d, dim_z=d)
        self._kf.H = np.hstack([np.eye(d), np.zeros((d, d))])
        self._f_cache: tuple[float, np.ndarray, np.ndarray] | None = None
        self.reset()

    # -- filterpy views ------------------------------------------------------------------------
    @property
    def x(self) -> np.ndarray:
        return np.asarray(self._kf.x, dtype=np.float64).reshape(-1).copy()

    @property
    def P(self) -> np.ndarray:
        return np.array(self._kf.P, dtype=np.float64)

    @property
    def F(self) -> np.ndarray:
        return np.array(self._kf.F)

    @property
    def Q(self) -> np.ndarray:
        return np.array(self._kf.Q)

    @property
    def H(self) -> np.ndarray:
        return np.array(self._kf.H)

    @property
    def R(self) -> np.ndarray:
        return np.array(self._kf.R)

    @property
    def coasting(self) -> bool:
        """Initialised, not lost, but the latest update brought no accepted measurement."""
        return self.initialized and not self._last_accepted and not self.lost

    @property
    def lost(self) -> bool:
        return (not self.initialized) or self.time_since_update_s > self.cfg.max_coast_s

    # -- lifecycle ----------------------------------------------------------------------------
    def reset(self) -> None:
        d = self.cfg.dims
        self._kf.x = np.zeros(2 * d)
        self._kf.P = np.eye(2 * d)
        self.initialized = False
        self.time_since_update_s = math.inf
        self.y = np.zeros(d)
        self.mahalanobis2 = math.nan
        self._rejects = 0
        self._last_accepted = False

    def _initialise(self, z: np.ndarray, r_var: float) -> None:
        d = self.cfg.dims
        self._kf.x = np.concatenate([z, np.zeros(d)])
        self._kf.P = np.diag(np.r_[np.full(d, r_var), np.full(d, self.cfg.init_vel_std_m_s**2)])
        self._kf.R = np.eye(d) * r_var
        self.initialized = True
        self.time_since_update_s = 0.0
        self.y = np.zeros(d)
        self._rejects = 0
        self._last_accepted = True

    def predict(self, dt_s: float) -> None:
        dt = _check_dt(dt_s)
        self.time_since_update_s += dt
        if not self.initialized:
            return
        if self._f_cache is None or self._f_cache[0] != dt:
            self._f_cache = (dt, *_cv_blocks(self.cfg.dims, dt, self.cfg.accel_noise_m_s2))
        _, f, q = self._f_cache
        self._kf.predict(F=f, Q=q)

    def update(self, z_m: np.ndarray | None, range_m: float | None = None) -> UpdateResult:
        """Fuse one detection ``z_m`` (world frame, (dims,) or longer: extra axes are ignored).
        ``None`` = no detection this frame."""
        self._last_accepted = False
        self.mahalanobis2 = math.nan
        if z_m is None:
            self._kf.update(None)
            self.y = np.zeros(self.cfg.dims)
            return UpdateResult(False, "none", math.nan)
        z = np.asarray(z_m, dtype=np.float64).reshape(-1)[: self.cfg.dims]
        if z.shape[0] != self.cfg.dims:
            raise ValueError(f"z_m: expected at least {self.cfg.dims} values, got {z.shape[0]}")
        if range_m is not None and not math.isfinite(float(range_m)):
            return UpdateResult(False, "nonfinite", math.nan)
        r = _check_range(range_m)
        if not np.all(np.isfinite(z)):
            return UpdateResult(False, "nonfinite", math.nan)
        r_var = float(self.cfg.meas_var_m2(r))
        if not self.initialized:
            self._initialise(z, r_var)
            return UpdateResult(True, "init", math.nan)
        kf = self._kf
        y = z - kf.H @ kf.x
        s = kf.H @ kf.P @ kf.H.T + np.eye(self.cfg.dims) * r_var
        m2 = float(y @ np.linalg.solve(s, y))
        self.mahalanobis2 = m2
        if m2 > self.cfg.gate:
            if self._rejects >= self.cfg.max_consecutive_rejects:
                logger.info("track re-initialised after %d gated detections", self._rejects)
                self._initialise(z, r_var)
                self.mahalanobis2 = m2
                return UpdateResult(True, "reinit", m2)
            self._rejects += 1
            return UpdateResult(False, "gated", m2)
        kf.R = np.eye(self.cfg.dims) * r_var
        kf.update(z)
        self.y = np.asarray(kf.y, dtype=np.float64).reshape(-1).copy()
        self._rejects = 0
        self.time_since_update_s = 0.0
        self._last_accepted = True
        return UpdateResult(True, "ok", m2)

    def update_relative(self, rel_m: np.ndarray, drone_pos_m: np.ndarray) -> UpdateResult:
        """A detection as gate minus drone (world axes): z = drone + rel, range = |rel|."""
        rel = np.asarray(rel_m, dtype=np.float64).reshape(-1)
        drone = np.asarray(drone_pos_m, dtype=np.float64).reshape(-1)
        rng = float(np.linalg.norm(rel))
        return self.update(drone[: rel.shape[0]] + rel, rng if math.isfinite(rng) else math.inf)

    # -- prediction ---------------------------------------------------------------------------
    def predict_ahead(self, tau_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(pos, vel) of the gate at t + tau under the CV model; the state is not touched."""
        if not self.initialized:
            raise TrackerError("predict_ahead: no detection yet")
        d = self.cfg.dims
        x = self.x
        return x[:d] + float(tau_s) * x[d:], x[d:].copy()

    def relative_prediction(
        self, drone_pos_m: np.ndarray, drone_vel_m_s: np.ndarray, v_max_m_s: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """(rel_pos (3,), rel_vel (3,)): the gate predicted at t + tau minus the drone now, with
        tau = |p_est - drone| / v_max (the thesis' time to reach the gate)."""
        if not self.initialized:
            raise TrackerError("relative_prediction: no detection yet")
        d = self.cfg.dims
        drone = np.asarray(drone_pos_m, dtype=np.float64).reshape(3)
        dvel = np.asarray(drone_vel_m_s, dtype=np.float64).reshape(3)
        x = self.x
        tau = float(time_to_reach_s(np.linalg.norm(x[:d] - drone[:d]), v_max_m_s))
        pos, vel = self.predict_ahead(tau)
        rel_pos = np.zeros(3)
        rel_vel = np.zeros(3)
        rel_pos[:d] = pos - drone[:d]
        rel_vel[:d] = vel - dvel[:d]
        return rel_pos, rel_vel


class BatchedTrackStatus:
    """Track status of N filters, shared by the batched CV tracker and the batched EKF (they
    keep ``initialized``, ``last_accepted``, ``time_since_update_s`` and ``cfg`` alike)."""

    cfg: TrackerConfig
    initialized: np.ndarray
    last_accepted: np.ndarray
    time_since_update_s: np.ndarray

    @property
    def lost(self) -> np.ndarray:
        return ~self.initialized | (self.time_since_update_s > self.cfg.max_coast_s)

    @property
    def coasting(self) -> np.ndarray:
        return self.initialized & ~self.last_accepted & ~self.lost


class BatchedTracker(BatchedTrackStatus):
    """N independent GateTrackers in numpy (the thesis' "SIMD" Kalman filter), for vector envs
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
        self.initialized = np.zeros(self.n, dtype=bool)
        self.time_since_update_s = np.full(self.n, math.inf)
        self.rejects = np.zeros(self.n, dtype=np.int64)
        self.mahalanobis2 = np.full(self.n, math.nan)
        self.last_accepted = np.zeros(self.n, dtype=bool)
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
        self.initialized[m] = False
        self.time_since_update_s[m] = math.inf
        self.rejects[m] = 0
        self.mahalanobis2[m] = math.nan
        self.last_accepted[m] = False
        self._n_live = int(self.initialized.sum())

    def predict(self, dt_s: float) -> None:
        dt = _check_dt(dt_s)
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
        self.initialized[rows] = True
        self.time_since_update_s[rows] = 0.0
        self.rejects[rows] = 0
        self.last_accepted[rows] = True
        self._n_live = int(self.initialized.sum())

    def update(self, z_m: np.ndarray, range_m: np.ndarray) -> np.ndarray:
        """Fuse one frame: ``z_m`` (n, dims) world frame (extra columns ignored), an all-NaN row
        = no detection; ``range_m`` (n,). Returns the (n,) int8 ``CODE_*`` of every filter."""
        d = self.cfg.dims
        z = np.asarray(z_m, dtype=np.float64).reshape(self.n, -1)[:, :d]
        rng = np.asarray(range_m, dtype=np.float64)
        if rng.shape != (self.n,):
            rng = np.broadcast_to(rng, (self.n,))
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
                self.rejects[:] = 0
                self.time_since_update_s[:] = 0.0
                self.last_accepted[:] = True
                return np.ones(self.n, dtype=np.int8)  # CODE_OK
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
        none = np.isnan(z).all(axis=1)
        finite = np.isfinite(z).all(axis=1) & np.isfinite(rng)
        if np.any(rng[finite] < 0.0):
            raise ValueError("range_m: must be >= 0 where a detection is given")
        codes = np.full(self.n, CODE_NONFINITE, dtype=np.int8)
        codes[none] = CODE_NONE
        self.mahalanobis2[:] = math.nan
        r_var = np.where(finite, self.cfg.meas_var_m2(np.where(finite, rng, 0.0)), 1.0)
        zs = np.where(finite[:, None], z, 0.0)

        init = finite & ~self.initialized
        live = finite & self.initialized
        y = zs - self.p
        s = self.ppp + r_var[:, None]
        m2 = np.sum(y * y / s, axis=1)
        self.mahalanobis2[live] = m2[live]
        outside = live & (m2 > self.cfg.gate)
        reinit = outside & (self.rejects >= self.cfg.max_consecutive_rejects)
        gated = outside & ~reinit
        ok = live & ~outside

        self._kalman_step(y, s, r_var[:, None], ok)
        self.rejects[ok] = 0
        self.time_since_update_s[ok] = 0.0
        self.last_accepted[ok] = True
        self.rejects[gated] += 1

        restart = init | reinit
        if np.any(restart):
            self._start(restart, zs, r_var)
        codes[ok] = CODE_OK
        codes[init] = CODE_INIT
        codes[gated] = CODE_GATED
        codes[reinit] = CODE_REINIT
        return codes

    def predict_ahead(self, tau_s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """(pos, vel), (n, dims) each, at t + tau (scalar or (n,)); the state is not touched.
        Rows never initialised are NaN."""
        tau = np.broadcast_to(np.asarray(tau_s, dtype=np.float64), (self.n,))
        pos = self.p + tau[:, None] * self.v
        vel = self.v.copy()
        pos[~self.initialized] = math.nan
        vel[~self.initialized] = math.nan
        return pos, vel

    def relative_prediction(
        self, drone_pos_m: np.ndarray, drone_vel_m_s: np.ndarray, v_max_m_s: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """(rel_pos (n, 3), rel_vel (n, 3)) as :meth:`GateTracker.relative_prediction`; rows of
        filters that never had a detection are NaN (check ``initialized``, use a fallback)."""
        d = self.cfg.dims
        drone = np.asarray(drone_pos_m, dtype=np.float64).reshape(self.n, 3)
        dvel = np.asarray(drone_vel_m_s, dtype=np.float64).reshape(self.n, 3)
        tau = time_to_reach_s(np.linalg.norm(self.p - drone[:, :d], axis=1), v_max_m_s)
        pos, vel = self.predict_ahead(tau)
        rel_pos = np.zeros((self.n, 3))
        rel_vel = np.zeros((self.n, 3))
        rel_pos[:, :d] = pos - drone[:, :d]
        rel_vel[:, :d] = vel - dvel[:, :d]
        bad = ~self.initialized
        rel_pos[bad] = math.nan
        rel_vel[bad] = math.nan
        return rel_pos, rel_vel


class ScalarCVTracker:
    """One gate's CV filter in plain Python floats: :class:`BatchedTracker`'s arithmetic for a
    single row, operation for operation and in the same order, so the results are bit-identical
    (tested). For the daemon's per-tick path: with one or two gates and three axes, numpy's
    ~1 us per call on tiny arrays costs more than the 2x2 algebra itself (~5 us here vs ~60).

    State per axis: ``p``, ``v`` and P's ``ppp``, ``ppv``, ``pvv`` (lists of ``dims`` floats).
    Before the first detection ``p`` and ``v`` are 0 and P is not propagated (the batched form
    propagates it; either way initialisation overwrites it).
    """

    __slots__ = ("_gate", "_init_vvar", "_q", "_s0", "_sk", "cfg", "initialized",
                 "last_accepted", "mahalanobis2", "p", "ppp", "ppv", "pvv", "rejects",
                 "time_since_update_s", "v")

    def __init__(self, cfg: TrackerConfig | None = None) -> None:
        self.cfg = cfg or TrackerConfig()
        self._q = float(self.cfg.accel_noise_m_s2)
        self._s0 = float(self.cfg.meas_noise_m)
        self._sk = float(self.cfg.meas_noise_per_m)
        self._gate = self.cfg.gate
        self._init_vvar = self.cfg.init_vel_std_m_s**2
        self.reset()

    def reset(self) -> None:
        d = self.cfg.dims
        self.p = [0.0] * d
        self.v = [0.0] * d
        self.ppp = [1.0] * d
        self.ppv = [0.0] * d
        self.pvv = [1.0] * d
        self.initialized = False
        self.time_since_update_s = math.inf
        self.rejects = 0
        self.mahalanobis2 = math.nan
        self.last_accepted = False

    def copy(self) -> ScalarCVTracker:
        """An independent copy (the state lists are copied)."""
        out = ScalarCVTracker.__new__(ScalarCVTracker)
        for name in self.__slots__:
            setattr(out, name, getattr(self, name))
        for name in ("p", "v", "ppp", "ppv", "pvv"):
            setattr(out, name, list(getattr(self, name)))
        return out

    def predict(self, dt_s: float) -> None:
        dt = _check_dt(dt_s)
        self.time_since_update_s += dt
        if not self.initialized:
            return
        q = self._q
        # The batched form's expressions, grouped exactly as numpy evaluates them.
        c_pp = q * dt**3 / 3.0
        c_pv = q * dt**2 / 2.0
        c_vv = q * dt
        two_dt = 2.0 * dt
        dt2 = dt * dt
        p, v, ppp, ppv, pvv = self.p, self.v, self.ppp, self.ppv, self.pvv
        for i in range(len(p)):
            p[i] += dt * v[i]
            ppp[i] += two_dt * ppv[i] + dt2 * pvv[i] + c_pp
            ppv[i] += dt * pvv[i] + c_pv
            pvv[i] += c_vv

    def update(self, z_m: tuple[float, ...] | list[float], range_m: float) -> int:
        """Fuse one detection (world frame, ``dims`` or more values: extra ones are ignored;
        all-NaN = no detection). Returns the ``CODE_*`` that ``BatchedTracker.update`` gives
        this row."""
        d = self.cfg.dims
        z = [float(x) for x in z_m[:d]]
        self.last_accepted = False
        self.mahalanobis2 = math.nan
        if all(math.isnan(x) for x in z):
            return CODE_NONE
        rng = float(range_m)
        if not (math.isfinite(rng) and all(math.isfinite(x) for x in z)):
            return CODE_NONFINITE
        if rng < 0.0:
            raise ValueError("range_m: must be >= 0 where a detection is given")
        sigma = self._s0 + self._sk * rng
        r_var = sigma * sigma  # numpy's x**2 is x*x; Python's float ** 2 may differ by an ulp
        if not self.initialized:
            self._start(z, r_var)
            return CODE_INIT
        p, ppp = self.p, self.ppp
        y = [z[i] - p[i] for i in range(d)]
        s = [ppp[i] + r_var for i in range(d)]
        m2 = 0.0
        for i in range(d):  # numpy sums the (n, d) rows left to right; so does this
            m2 = m2 + y[i] * y[i] / s[i] if i else y[i] * y[i] / s[i]
        self.mahalanobis2 = m2
        if m2 > self._gate:
            if self.rejects >= self.cfg.max_consecutive_rejects:
                self._start(z, r_var)
                return CODE_REINIT
            self.rejects += 1
            return CODE_GATED
        v, ppv, pvv = self.v, self.ppv, self.pvv
        for i in range(d):
            si = s[i]
            kp = ppp[i] / si
            kv = ppv[i] / si
            rs = r_var / si
            p[i] += kp * y[i]
            v[i] += kv * y[i]
            pvv[i] -= kv * ppv[i]
            ppv[i] *= rs
            ppp[i] *= rs
        self.rejects = 0
        self.time_since_update_s = 0.0
        self.last_accepted = True
        return CODE_OK

    def _start(self, z: list[float], r_var: float) -> None:
        d = self.cfg.dims
        self.p = list(z)
        self.v = [0.0] * d
        self.ppp = [r_var] * d
        self.ppv = [0.0] * d
        self.pvv = [self._init_vvar] * d
        self.initialized = True
        self.time_since_update_s = 0.0
        self.rejects = 0
        self.last_accepted = True


def code_name(code: int) -> str:
    """``CODE_*`` -> the reason string of :class:`UpdateResult`."""
    return CODE_NAMES[int(code)]


def code_of(reason: str) -> int:
    return _CODE_BY_NAME[reason]


# ---------------------------------------------------------------------------------------------
# Pendulum EKF


@dataclass(frozen=True)
class PendulumEKFConfig:
    """Priors and process noise of :class:`PendulumEKF` (state [th, th_dot, w, L])."""

    omega_init_rad_s: float = 0.675  # prior on w: the middle of the default course's range
    omega_std_rad_s: float = 0.25  # its 1-sigma
    rate_std_rad_s: float = 0.5  # initial th_dot std (Θ w <= 0.45 * 0.9 on the default course)
    angle_accel_noise: float = 1e-3  # spectral density of unmodelled angular acceleration
    omega_noise: float = 1e-5  # random walk of w (rad^2/s^3): the swing is nearly periodic
    length_noise: float = 1e-6  # random walk of L (m^2/s): the rod does not change
    omega_min_rad_s: float = 0.05  # w is kept in [min, max] so the transition stays defined
    omega_max_rad_s: float = 10.0

    def __post_init__(self) -> None:
        _check_positive("omega_init_rad_s", self.omega_init_rad_s, hi=100.0)
        _check_positive("omega_std_rad_s", self.omega_std_rad_s, hi=100.0)
        _check_positive("rate_std_rad_s", self.rate_std_rad_s, hi=100.0)
        _check_positive("angle_accel_noise", self.angle_accel_noise, hi=1e3, allow_zero=True)
        _check_positive("omega_noise", self.omega_noise, hi=1e3, allow_zero=True)
        _check_positive("length_noise", self.length_noise, hi=1e3, allow_zero=True)
        _check_positive("omega_min_rad_s", self.omega_min_rad_s, hi=100.0)
        if not self.omega_min_rad_s < self.omega_max_rad_s <= 1000.0:
            raise ValueError(
                f"omega_max_rad_s: must be in (omega_min_rad_s={self.omega_min_rad_s}, 1000],"
                f" got {self.omega_max_rad_s!r}"
            )


def _oscillator(x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact transition of th'' = -w^2 th over dt for state [th, th_dot, w, L], and its
    Jacobian."""
    th, thd, w, length = x
    c = math.cos(w * dt)
    s = math.sin(w * dt)
    out = np.array([th * c + thd * s / w, -th * w * s + thd * c, w, length])
    jac = np.eye(4)
    jac[0, :3] = (c, s / w, -th * s * dt + thd * (c * dt / w - s / w**2))
    jac[1, :3] = (-w * s, c, -th * (s + w * c * dt) - thd * s * dt)
    return out, jac


class PendulumEKF:
    """One swinging gate with a known pivot: c = pivot + L (0, sin th, -cos th), th'' = -w^2 th.
    State x = [th (rad), th_dot (rad/s), w (rad/s), L (m)]; measures the world (y, z) of the
    centre. Same interface as :class:`GateTracker` (positions and velocities are 3D)."""

    def __init__(
        self,
        pivot_m: np.ndarray,
        cfg: TrackerConfig | None = None,
        ekf_cfg: PendulumEKFConfig | None = None,
    ) -> None:
        self.pivot_m = np.asarray(pivot_m, dtype=np.float64).reshape(3).copy()
        if not np.all(np.isfinite(self.pivot_m)):
            raise ValueError(f"pivot_m: must be finite, got {pivot_m!r}")
        self.cfg = cfg or TrackerConfig()
        self.ekf_cfg = ekf_cfg or PendulumEKFConfig()
        self.gate = CHI2_999[2] if self.cfg.gate_chi2 is None else float(self.cfg.gate_chi2)
        self.reset()

    def reset(self) -> None:
        self.x = np.array([0.0, 0.0, self.ekf_cfg.omega_init_rad_s, 1.0])
        self.P = np.eye(4)
        self.initialized = False
        self.time_since_update_s = math.inf
        self.y = np.zeros(2)
        self.mahalanobis2 = math.nan
        self._rejects = 0
        self._last_accepted = False

    @property
    def lost(self) -> bool:
        return (not self.initialized) or self.time_since_update_s > self.cfg.max_coast_s

    @property
    def coasting(self) -> bool:
        return self.initialized and not self._last_accepted and not self.lost

    def _initialise(self, zyz: np.ndarray, r_var: float) -> None:
        e = self.ekf_cfg
        d = zyz - self.pivot_m[1:]
        length = max(float(np.hypot(d[0], d[1])), 1e-3)
        self.x = np.array([math.atan2(d[0], -d[1]), 0.0, e.omega_init_rad_s, length])
        self.P = np.diag([r_var / length**2, e.rate_std_rad_s**2, e.omega_std_rad_s**2, r_var])
        self.initialized = True
        self.time_since_update_s = 0.0
        self._rejects = 0
        self._last_accepted = True

    def predict(self, dt_s: float) -> None:
        dt = _check_dt(dt_s)
        self.time_since_update_s += dt
        if not self.initialized or dt == 0.0:
            return
        e = self.ekf_cfg
        self.x, jac = _oscillator(self.x, dt)
        q = np.zeros((4, 4))
        qa = e.angle_accel_noise
        q[:2, :2] = qa * np.array([[dt**3 / 3.0, dt**2 / 2.0], [dt**2 / 2.0, dt]])
        q[2, 2] = e.omega_noise * dt
        q[3, 3] = e.length_noise * dt
        self.P = jac @ self.P @ jac.T + q

    def _h(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        th, _, _, length = x
        s, c = math.sin(th), math.cos(th)
        h = self.pivot_m[1:] + length * np.array([s, -c])
        jac = np.array([[length * c, 0.0, 0.0, s], [length * s, 0.0, 0.0, -c]])
        return h, jac

    def update(self, z_m: np.ndarray | None, range_m: float | None = None) -> UpdateResult:
        """Fuse a world-frame detection (3,) (its x is ignored: the gate swings in y-z)."""
        self._last_accepted = False
        self.mahalanobis2 = math.nan
        if z_m is None:
            self.y = np.zeros(2)
            return UpdateResult(False, "none", math.nan)
        z = np.asarray(z_m, dtype=np.float64).reshape(-1)
        if z.shape[0] != 3:
            raise ValueError(f"z_m: expected 3 values (x, y, z), got {z.shape[0]}")
        if range_m is not None and not math.isfinite(float(range_m)):
            return UpdateResult(False, "nonfinite", math.nan)
        r_var = float(self.cfg.meas_var_m2(_check_range(range_m)))
        if not np.all(np.isfinite(z)):
            return UpdateResult(False, "nonfinite", math.nan)
        zyz = z[1:]
        if not self.initialized:
            self._initialise(zyz, r_var)
            return UpdateResult(True, "init", math.nan)
        h, jac = self._h(self.x)
        y = zyz - h
        r = np.eye(2) * r_var
        s = jac @ self.P @ jac.T + r
        m2 = float(y @ np.linalg.solve(s, y))
        self.mahalanobis2 = m2
        if m2 > self.gate:
            if self._rejects >= self.cfg.max_consecutive_rejects:
                logger.info("pendulum track re-initialised after %d gated detections", self._rejects)
                self._initialise(zyz, r_var)
                self.mahalanobis2 = m2
                return UpdateResult(True, "reinit", m2)
            self._rejects += 1
            return UpdateResult(False, "gated", m2)
        k = np.linalg.solve(s, jac @ self.P).T  # P H' S^-1 (S symmetric)
        self.x = self.x + k @ y
        i_kh = np.eye(4) - k @ jac
        p_new = i_kh @ self.P @ i_kh.T + k @ r @ k.T
        self.P = 0.5 * (p_new + p_new.T)  # keep P exactly symmetric over long runs
        e = self.ekf_cfg
        self.x[2] = min(max(self.x[2], e.omega_min_rad_s), e.omega_max_rad_s)
        self.x[3] = max(self.x[3], 1e-3)
        self.y = y
        self._rejects = 0
        self.time_since_update_s = 0.0
        self._last_accepted = True
        return UpdateResult(True, "ok", m2)

    def update_relative(self, rel_m: np.ndarray, drone_pos_m: np.ndarray) -> UpdateResult:
        rel = np.asarray(rel_m, dtype=np.float64).reshape(3)
        drone = np.asarray(drone_pos_m, dtype=np.float64).reshape(3)
        rng = float(np.linalg.norm(rel))
        return self.update(drone + rel, rng if math.isfinite(rng) else math.inf)

    def _centre(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        th, thd, _, length = x
        s, c = math.sin(th), math.cos(th)
        pos = self.pivot_m + length * np.array([0.0, s, -c])
        vel = np.array([0.0, length * c * thd, length * s * thd])
        return pos, vel

    @property
    def position_m(self) -> np.ndarray:
        """The current centre estimate (3,)."""
        return self._centre(self.x)[0]

    def predict_ahead(self, tau_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(pos (3,), vel (3,)) of the centre at t + tau; the state is not touched."""
        if not self.initialized:
            raise TrackerError("predict_ahead: no detection yet")
        xa, _ = _oscillator(self.x.copy(), float(tau_s))
        return self._centre(xa)

    def relative_prediction(
        self, drone_pos_m: np.ndarray, drone_vel_m_s: np.ndarray, v_max_m_s: float
    ) -> tuple[np.ndarray, np.ndarray]:
        if not self.initialized:
            raise TrackerError("relative_prediction: no detection yet")
        drone = np.asarray(drone_pos_m, dtype=np.float64).reshape(3)
        dvel = np.asarray(drone_vel_m_s, dtype=np.float64).reshape(3)
        tau = float(time_to_reach_s(np.linalg.norm(self.position_m - drone), v_max_m_s))
        pos, vel = self.predict_ahead(tau)
        return pos - drone, vel - dvel


TrackerKind = Literal["cv", "pendulum_ekf"]


def make_tracker(
    kind: TrackerKind = "cv",
    cfg: TrackerConfig | None = None,
    pivot_m: np.ndarray | None = None,
    ekf_cfg: PendulumEKFConfig | None = None,
) -> GateTracker | PendulumEKF:
    """A single-gate tracker: ``"cv"`` (no pivot needed) or ``"pendulum_ekf"`` (needs the pivot
    and 3D tracking)."""
    cfg = cfg or TrackerConfig()
    if kind == "cv":
        return GateTracker(cfg)
    if kind == "pendulum_ekf":
        if pivot_m is None:
            raise ValueError("pivot_m: the pendulum EKF needs the gate's pivot (course.gates[i])")
        if cfg.dims != 3:
            raise ValueError(f"dims: the pendulum EKF tracks 3D (y-z swing), got dims={cfg.dims}")
        return PendulumEKF(pivot_m, cfg, ekf_cfg)
    raise ValueError(f"kind: must be 'cv' or 'pendulum_ekf', got {kind!r}")


#: CV settings tuned for the default course's swinging gates (tests/benchmarks/tracker_throughput
#: --rmse): with tau up to 2.7 s a pendulum's curvature makes any velocity noise or lag cost more
#: than it gains, so the best CV filter is a slow, almost position-only smoother. These are the
#: defaults; ``FAST_CV`` tracks fast manoeuvres but predicts worse than the raw detection there.
SWINGING_GATE_CV = TrackerConfig(accel_noise_m_s2=0.03, init_vel_std_m_s=0.05)
FAST_CV = TrackerConfig(accel_noise_m_s2=1.5, init_vel_std_m_s=1.5)


class ScalarPendulumEKF:
    """:class:`PendulumEKF` in plain Python floats, for the daemon's per-tick path: on a 4-state,
    2-measurement filter numpy's ~1 us per call on tiny arrays (a dozen matmuls, two solves, the
    Joseph form) costs far more than the algebra (~600 us per tick vs ~30 here).

    Same maths, same order of decisions: the exact oscillator transition (the expressions of
    ``_oscillator``), the first-order (y, z) measurement, the Joseph-form update symmetrised
    afterwards, w and L clamped, the same gating / re-initialisation and the same ``CODE_*``
    (``code_of(PendulumEKF.update(...).reason)``). It exploits the structure instead of dense
    4x4 products: the transition Jacobian differs from I only in rows 0-1 (columns 0-2) and the
    measurement Jacobian H only has columns 0 and 3, so I - K H differs from I only in columns
    0 and 3. That reorders sums, so the results agree with ``PendulumEKF`` to round-off (tested
    to 1e-9 over 1000 steps with dropouts, outliers and NaN/inf), not bit for bit.

    State ``x`` = [th, th_dot, w, L] and ``P`` (4 lists of 4 floats, row-major).
    """

    __slots__ = ("P", "_gate", "_lmin", "_qa", "_ql", "_qw", "_s0", "_sk", "_wmax", "_wmin",
                 "cfg", "ekf_cfg", "initialized", "last_accepted", "mahalanobis2", "pivot_m",
                 "rejects", "time_since_update_s", "x")

    def __init__(
        self,
        pivot_m: np.ndarray | list[float] | tuple[float, ...],
        cfg: TrackerConfig | None = None,
        ekf_cfg: PendulumEKFConfig | None = None,
    ) -> None:
        piv = [float(v) for v in np.asarray(pivot_m, dtype=np.float64).reshape(3).tolist()]
        if not all(math.isfinite(v) for v in piv):
            raise ValueError(f"pivot_m: must be finite, got {pivot_m!r}")
        self.pivot_m = piv
        self.cfg = cfg or TrackerConfig()
        self.ekf_cfg = ekf_cfg or PendulumEKFConfig()
        e = self.ekf_cfg
        self._gate = CHI2_999[2] if self.cfg.gate_chi2 is None else float(self.cfg.gate_chi2)
        self._s0 = float(self.cfg.meas_noise_m)
        self._sk = float(self.cfg.meas_noise_per_m)
        self._qa = float(e.angle_accel_noise)
        self._qw = float(e.omega_noise)
        self._ql = float(e.length_noise)
        self._wmin = float(e.omega_min_rad_s)
        self._wmax = float(e.omega_max_rad_s)
        self._lmin = 1e-3
        self.reset()

    def reset(self) -> None:
        self.x = [0.0, 0.0, float(self.ekf_cfg.omega_init_rad_s), 1.0]
        self.P = [[1.0 if i == j else 0.0 for j in range(4)] for i in range(4)]
        self.initialized = False
        self.time_since_update_s = math.inf
        self.mahalanobis2 = math.nan
        self.rejects = 0
        self.last_accepted = False

    def copy(self) -> ScalarPendulumEKF:
        """An independent copy (state lists copied; configs and pivot shared, never mutated)."""
        out = ScalarPendulumEKF.__new__(ScalarPendulumEKF)
        for name in self.__slots__:
            setattr(out, name, getattr(self, name))
        out.x = list(self.x)
        out.P = [list(row) for row in self.P]
        return out

    @property
    def lost(self) -> bool:
        return (not self.initialized) or self.time_since_update_s > self.cfg.max_coast_s

    @property
    def coasting(self) -> bool:
        return self.initialized and not self.last_accepted and not self.lost

    def _initialise(self, zy: float, zz: float, r_var: float) -> None:
        e = self.ekf_cfg
        dy = zy - self.pivot_m[1]
        dz = zz - self.pivot_m[2]
        length = max(math.hypot(dy, dz), self._lmin)
        self.x = [math.atan2(dy, -dz), 0.0, float(e.omega_init_rad_s), length]
        diag = (r_var / length**2, e.rate_std_rad_s**2, e.omega_std_rad_s**2, r_var)
        self.P = [[diag[i] if i == j else 0.0 for j in range(4)] for i in range(4)]
        self.initialized = True
        self.time_since_update_s = 0.0
        self.rejects = 0
        self.last_accepted = True

    def predict(self, dt_s: float) -> None:
        dt = _check_dt(dt_s)
        self.time_since_update_s += dt
        if not self.initialized or dt == 0.0:
            return
        th, thd, w, length = self.x
        c = math.cos(w * dt)
        s = math.sin(w * dt)
        self.x = [th * c + thd * s / w, -th * w * s + thd * c, w, length]
        # Jacobian rows 0 and 1 (columns 0-2; column 3 is 0; rows 2-3 are I), as in _oscillator.
        a0, a1, a2 = c, s / w, -th * s * dt + thd * (c * dt / w - s / w**2)
        b0, b1, b2 = -w * s, c, -th * (s + w * c * dt) - thd * s * dt
        (p00, p01, p02, p03), (_, p11, p12, p13), (_, _, p22, p23), (_, _, _, p33) = self.P
        # J P, rows 0 and 1 (rows 2 and 3 are P's); P is symmetric, so p10 = p01 etc.
        r00 = a0 * p00 + a1 * p01 + a2 * p02
        r01 = a0 * p01 + a1 * p11 + a2 * p12
        r02 = a0 * p02 + a1 * p12 + a2 * p22
        r03 = a0 * p03 + a1 * p13 + a2 * p23
        r10 = b0 * p00 + b1 * p01 + b2 * p02
        r11 = b0 * p01 + b1 * p11 + b2 * p12
        r12 = b0 * p02 + b1 * p12 + b2 * p22
        r13 = b0 * p03 + b1 * p13 + b2 * p23
        # (J P) J' + Q, upper triangle (J P J' is symmetric; mirroring keeps P exactly so).
        qa = self._qa
        n00 = r00 * a0 + r01 * a1 + r02 * a2 + qa * (dt**3 / 3.0)
        n01 = r00 * b0 + r01 * b1 + r02 * b2 + qa * (dt**2 / 2.0)
        n11 = r10 * b0 + r11 * b1 + r12 * b2 + qa * dt
        n22 = p22 + self._qw * dt
        n33 = p33 + self._ql * dt
        self.P = [[n00, n01, r02, r03], [n01, n11, r12, r13], [r02, r12, n22, p23],
                  [r03, r13, p23, n33]]

    def update(self, z_m: list[float] | tuple[float, ...] | None, range_m: float | None = None
               ) -> int:
        """Fuse a world-frame detection (3 values; x is ignored: the gate swings in y-z).
        ``None`` = no detection. Returns the ``CODE_*`` of ``PendulumEKF.update``'s reason."""
        self.last_accepted = False
        self.mahalanobis2 = math.nan
        if z_m is None:
            return CODE_NONE
        if len(z_m) != 3:
            raise ValueError(f"z_m: expected 3 values (x, y, z), got {len(z_m)}")
        zx, zy, zz = float(z_m[0]), float(z_m[1]), float(z_m[2])
        if range_m is not None and not math.isfinite(float(range_m)):
            return CODE_NONFINITE
        sigma = self._s0 + self._sk * _check_range(range_m)
        r_var = sigma**2
        if not (math.isfinite(zx) and math.isfinite(zy) and math.isfinite(zz)):
            return CODE_NONFINITE
        if not self.initialized:
            self._initialise(zy, zz, r_var)
            return CODE_INIT
        return self._fuse(zy, zz, r_var)

    def _fuse(self, zy: float, zz: float, r_var: float) -> int:
        th, _, _, length = self.x
        sn, cs = math.sin(th), math.cos(th)
        y0 = zy - (self.pivot_m[1] + length * sn)
        y1 = zz - (self.pivot_m[2] + length * -cs)
        # H = [[L c, 0, 0, s], [L s, 0, 0, -c]]: only columns 0 and 3.
        h00, h03, h10, h13 = length * cs, sn, length * sn, -cs
        (p00, p01, p02, p03), (_, p11, p12, p13), (_, _, p22, p23), (_, _, _, p33) = self.P
        # H P (2 x 4; P symmetric), then S = H P H' + R.
        g00 = h00 * p00 + h03 * p03
        g01 = h00 * p01 + h03 * p13
        g02 = h00 * p02 + h03 * p23
        g03 = h00 * p03 + h03 * p33
        g10 = h10 * p00 + h13 * p03
        g11 = h10 * p01 + h13 * p13
        g12 = h10 * p02 + h13 * p23
        g13 = h10 * p03 + h13 * p33
        s00 = g00 * h00 + g03 * h03 + r_var
        s01 = g00 * h10 + g03 * h13
        s10 = g10 * h00 + g13 * h03
        s11 = g10 * h10 + g13 * h13 + r_var
        det = s00 * s11 - s01 * s10
        i00, i01, i10, i11 = s11 / det, -s01 / det, -s10 / det, s00 / det
        m2 = y0 * (i00 * y0 + i01 * y1) + y1 * (i10 * y0 + i11 * y1)
        self.mahalanobis2 = m2
        if m2 > self._gate:
            if self.rejects >= self.cfg.max_consecutive_rejects:
                logger.info("pendulum track re-initialised after %d gated detections", self.rejects)
                self._initialise(zy, zz, r_var)
                self.mahalanobis2 = m2
                return CODE_REINIT
            self.rejects += 1
            return CODE_GATED
        # K = P H' S^-1 = (S^-1 H P)' (S symmetric): row i of K is (ka_i, kb_i).
        ka0, ka1, ka2, ka3 = (i00 * g00 + i01 * g10, i00 * g01 + i01 * g11,
                              i00 * g02 + i01 * g12, i00 * g03 + i01 * g13)
        kb0, kb1, kb2, kb3 = (i10 * g00 + i11 * g10, i10 * g01 + i11 * g11,
                              i10 * g02 + i11 * g12, i10 * g03 + i11 * g13)
        th, thd, w, length = self.x
        th += ka0 * y0 + kb0 * y1
        thd += ka1 * y0 + kb1 * y1
        w += ka2 * y0 + kb2 * y1
        length += ka3 * y0 + kb3 * y1
        # Joseph form (I - K H) P (I - K H)' + K R K'. I - K H = I - c e0' - d e3' with
        # c = K H[:, 0], d = K H[:, 3] (H has no other columns), so A = (I - K H) P is
        # P - c P[0, :] - d P[3, :] and A (I - K H)' is A - A[:, 0] c' - A[:, 3] d'.
        c0, c1, c2, c3 = (ka0 * h00 + kb0 * h10, ka1 * h00 + kb1 * h10,
                          ka2 * h00 + kb2 * h10, ka3 * h00 + kb3 * h10)
        d0, d1, d2, d3 = (ka0 * h03 + kb0 * h13, ka1 * h03 + kb1 * h13,
                          ka2 * h03 + kb2 * h13, ka3 * h03 + kb3 * h13)
        a00 = p00 - c0 * p00 - d0 * p03
        a01 = p01 - c0 * p01 - d0 * p13
        a02 = p02 - c0 * p02 - d0 * p23
        a03 = p03 - c0 * p03 - d0 * p33
        a10 = p01 - c1 * p00 - d1 * p03
        a11 = p11 - c1 * p01 - d1 * p13
        a12 = p12 - c1 * p02 - d1 * p23
        a13 = p13 - c1 * p03 - d1 * p33
        a20 = p02 - c2 * p00 - d2 * p03
        a22 = p22 - c2 * p02 - d2 * p23
        a23 = p23 - c2 * p03 - d2 * p33
        a30 = p03 - c3 * p00 - d3 * p03
        a33 = p33 - c3 * p03 - d3 * p33
        # upper triangle, mirrored: the symmetric part PendulumEKF keeps, to round-off
        b00 = a00 - a00 * c0 - a03 * d0 + r_var * (ka0 * ka0 + kb0 * kb0)
        b01 = a01 - a00 * c1 - a03 * d1 + r_var * (ka0 * ka1 + kb0 * kb1)
        b02 = a02 - a00 * c2 - a03 * d2 + r_var * (ka0 * ka2 + kb0 * kb2)
        b03 = a03 - a00 * c3 - a03 * d3 + r_var * (ka0 * ka3 + kb0 * kb3)
        b11 = a11 - a10 * c1 - a13 * d1 + r_var * (ka1 * ka1 + kb1 * kb1)
        b12 = a12 - a10 * c2 - a13 * d2 + r_var * (ka1 * ka2 + kb1 * kb2)
        b13 = a13 - a10 * c3 - a13 * d3 + r_var * (ka1 * ka3 + kb1 * kb3)
        b22 = a22 - a20 * c2 - a23 * d2 + r_var * (ka2 * ka2 + kb2 * kb2)
        b23 = a23 - a20 * c3 - a23 * d3 + r_var * (ka2 * ka3 + kb2 * kb3)
        b33 = a33 - a30 * c3 - a33 * d3 + r_var * (ka3 * ka3 + kb3 * kb3)
        self.P = [[b00, b01, b02, b03], [b01, b11, b12, b13], [b02, b12, b22, b23],
                  [b03, b13, b23, b33]]
        self.x = [th, thd, min(max(w, self._wmin), self._wmax), max(length, self._lmin)]
        self.rejects = 0
        self.time_since_update_s = 0.0
        self.last_accepted = True
        return CODE_OK

    def update_relative(self, rel_m: list[float] | tuple[float, ...],
                        drone_pos_m: list[float] | tuple[float, ...]) -> int:
        """A detection as gate minus drone (world axes): z = drone + rel, range = |rel|."""
        rx, ry, rz = (float(v) for v in rel_m)
        rng = math.sqrt(rx * rx + ry * ry + rz * rz)
        z = [float(drone_pos_m[0]) + rx, float(drone_pos_m[1]) + ry, float(drone_pos_m[2]) + rz]
        return self.update(z, rng if math.isfinite(rng) else math.inf)

    def _centre(self, th: float, thd: float, length: float) -> tuple[list[float], list[float]]:
        s, c = math.sin(th), math.cos(th)
        piv = self.pivot_m
        pos = [piv[0] + length * 0.0, piv[1] + length * s, piv[2] + length * -c]
        vel = [0.0, length * c * thd, length * s * thd]
        return pos, vel

    @property
    def p(self) -> list[float]:
        """The current centre estimate (3 floats)."""
        x = self.x
        return self._centre(x[0], x[1], x[3])[0]

    position_m = p

    def predict_ahead(self, tau_s: float) -> tuple[list[float], list[float]]:
        """(pos, vel) of the centre at t + tau (3 floats each); the state is not touched."""
        if not self.initialized:
            raise TrackerError("predict_ahead: no detection yet")
        th, thd, w, length = self.x
        tau = float(tau_s)
        c = math.cos(w * tau)
        s = math.sin(w * tau)
        return self._centre(th * c + thd * s / w, -th * w * s + thd * c, length)

    def relative(self, pos: list[float], vel: list[float], v_max_m_s: float
                 ) -> tuple[list[float], list[float]]:
        """``PendulumEKF.relative_prediction`` on plain floats: the centre predicted at
        t + tau minus the drone now, tau = |centre now - drone| / v_max."""
        if not self.initialized:
            raise TrackerError("relative_prediction: no detection yet")
        now = self.p
        d0, d1, d2 = now[0] - pos[0], now[1] - pos[1], now[2] - pos[2]
        tau = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) / v_max_m_s
        cp, cv = self.predict_ahead(tau)
        return ([cp[0] - pos[0], cp[1] - pos[1], cp[2] - pos[2]],
                [cv[0] - vel[0], cv[1] - vel[1], cv[2] - vel[2]])

    relative_prediction = relative

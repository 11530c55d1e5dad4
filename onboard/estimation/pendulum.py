"""The pendulum gate filter (the thesis' EKF chapter), in its two forms: on board (filterpy) and
batched (numpy).

Model. With the pivot known, the gate centre is c = pivot + L (0, sin th, -cos th) with
th'' = -w^2 th; the state [th, th_dot, w, L] is propagated with the exact harmonic-oscillator
transition (F = its Jacobian), the (y, z) measurement h(x) = pivot_yz + L (sin th, -cos th) is
linearised to first order (H = dh/dx), R = (s0 + k range)^2 I, and after each accepted update P is
symmetrised and w and L are clamped. It predicts far better than CV over a long horizon once w has
converged. The gate is chi-square with 2 degrees of freedom (only y, z are measured).

:class:`PendulumEKF` is that filter on ``filterpy.kalman.KalmanFilter`` given the linearised F,
Q, H and R each step (one per gate, on board), with the track management of
:class:`onboard.estimation.tracker.FilterpyTrack`. Two filterpy quirks: its predict sets
x = F x, the linearisation, so the exact transition is assigned after it (P = F P F' + Q is the
EKF's); its update takes y = z - H x, so it is given the pseudo-measurement z - h(x) + H x. Not
``ExtendedKalmanFilter``: its update inverts S with ``scipy.linalg.inv`` (no hook), which cost
more than the rest of the update; ``KalmanFilter`` has the ``inv`` hook (closed-form 2x2 here).

:class:`BatchedPendulumEKF` is n copies for the vector envs, with :class:`BatchedTracker`'s
interface (``reset``, ``predict``, ``update`` -> ``CODE_*``, ``predict_ahead``,
``relative_prediction``, ``initialized``, ``time_since_update_s``). Why it is cheap: the measurement
Jacobian H only has entries in columns th and L, so H P, S and K are a handful of elementwise
products on (n, 4) slices; S is 2x2 and inverted in closed form. Only the predict (J P J') and the
Joseph form need (n, 4, 4) matmuls. Every row is computed unmasked and the result selected with
``np.where``; rows that did not take a step keep their state bit for bit. It equals
:class:`PendulumEKF` to round-off (tests/onboard/test_estimator_equivalence.py).
"""

from __future__ import annotations

import functools
import logging
import math
from typing import Any

import numpy as np
from filterpy.kalman import KalmanFilter

from onboard.contract import time_to_reach_s
from onboard.estimation.config import MIN_LENGTH_M, PendulumEKFConfig, TrackerConfig, check_dt
from onboard.estimation.tracker import BatchedTrackStatus, FilterpyTrack

logger = logging.getLogger("onboard.estimation")


def _oscillator(x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact transition of th'' = -w^2 th over dt for state [th, th_dot, w, L], and its
    Jacobian at x."""
    th, thd, w, length = x.tolist()
    c = math.cos(w * dt)
    s = math.sin(w * dt)
    out = np.array([th * c + thd * s / w, -th * w * s + thd * c, w, length])
    jac = np.array([  # a flat list: numpy builds it faster than nested rows
        c, s / w, -th * s * dt + thd * (c * dt / w - s / (w * w)), 0.0,
        -w * s, c, -th * (s + w * c * dt) - thd * s * dt, 0.0,
        0.0, 0.0, 1.0, 0.0,
        0.0, 0.0, 0.0, 1.0,
    ]).reshape(4, 4)
    return out, jac


@functools.lru_cache(maxsize=16)
def _process_noise(e: PendulumEKFConfig, dt: float) -> np.ndarray:
    """Q over dt. Cached: the pipeline predicts every gate by the same dt, and filterpy only
    reads Q (callers must not write into it either)."""
    qa = e.angle_accel_noise
    q01 = qa * dt**2 / 2.0
    return np.array([
        [qa * dt**3 / 3.0, q01, 0.0, 0.0],
        [q01, qa * dt, 0.0, 0.0],
        [0.0, 0.0, e.omega_noise * dt, 0.0],
        [0.0, 0.0, 0.0, e.length_noise * dt],
    ])


def _inverse_2x2(s: np.ndarray) -> np.ndarray:
    """S^-1 in closed form, for filterpy's ``inv`` hook (cheaper than LAPACK on a 2x2)."""
    (a, b), (c, d) = s.tolist()
    det = a * d - b * c
    return np.array([[d / det, -b / det], [-c / det, a / det]])


class PendulumEKF(FilterpyTrack):
    """One swinging gate with a known pivot, on filterpy's ``KalmanFilter`` (module docstring). State
    x = [th (rad), th_dot (rad/s), w (rad/s), L (m)]; measures the world (y, z) of the centre
    (``update`` reads 3 values, x is ignored: the gate swings in y-z). Positions and velocities
    are 3D; a centre's x is its pivot's x."""

    def __init__(
        self,
        pivot_m: Any,
        cfg: TrackerConfig | None = None,
        ekf_cfg: PendulumEKFConfig | None = None,
    ) -> None:
        self.pivot_m = np.array(pivot_m, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(self.pivot_m)):
            raise ValueError(f"pivot_m: must be finite, got {pivot_m!r}")
        self.cfg = cfg or TrackerConfig()
        if self.cfg.dims != 3:
            raise ValueError(f"dims: the pendulum EKF tracks 3D (y-z swing), got {self.cfg.dims}")
        self.ekf_cfg = ekf_cfg or PendulumEKFConfig()
        self.gate = self.cfg.gate_2dof
        self.z_len = 3
        self._kf = KalmanFilter(dim_x=4, dim_z=2)
        self._kf.inv = _inverse_2x2
        self._pivot = self.pivot_m.tolist()
        self._eye2 = np.eye(2)
        # the pseudo-measurement and H of the last gating, for the update that follows it
        self._lin: tuple[tuple[float, float], np.ndarray] | None = None
        self.reset()

    def reset(self) -> None:
        self._kf.x = np.array([0.0, 0.0, self.ekf_cfg.omega_init_rad_s, 1.0])
        self._kf.P = np.eye(4)
        self._reset_status()

    def _start(self, z: list[float], r_var: float) -> None:
        e = self.ekf_cfg
        dy, dz = z[1] - self._pivot[1], z[2] - self._pivot[2]
        length = max(math.hypot(dy, dz), MIN_LENGTH_M)
        self._kf.x = np.array([math.atan2(dy, -dz), 0.0, e.omega_init_rad_s, length])
        self._kf.P = np.diag([r_var / length**2, e.rate_std_rad_s**2, e.omega_std_rad_s**2, r_var])
        self._started()

    def _propagate(self, dt: float) -> None:
        q = _process_noise(self.ekf_cfg, dt)
        kf = self._kf
        x_new, jac = _oscillator(kf.x, dt)
        kf.predict(F=jac, Q=q)  # P = J P J' + Q; filterpy's x = J x is only the linearisation,
        kf.x = x_new  # so the state takes the exact transition

    def _mahalanobis2(self, z: list[float], r_var: float) -> float:
        """With H = [[L c, 0, 0, s], [L s, 0, 0, -c]] (columns th and L only), S = H P H' + R
        is four products of P's (th, L) block; the 2x2 is inverted in closed form."""
        th, _, _, length = self._kf.x.tolist()
        sn, cs = math.sin(th), math.cos(th)
        h = (self._pivot[1] + length * sn, self._pivot[2] - length * cs)
        a0, a3, b0, b3 = length * cs, sn, length * sn, -cs  # H's non-zero entries
        p = self._kf.P
        p00, p03, p33 = float(p[0, 0]), float(p[0, 3]), float(p[3, 3])
        s00 = a0 * (a0 * p00 + a3 * p03) + a3 * (a0 * p03 + a3 * p33) + r_var
        s01 = b0 * (a0 * p00 + a3 * p03) + b3 * (a0 * p03 + a3 * p33)
        s11 = b0 * (b0 * p00 + b3 * p03) + b3 * (b0 * p03 + b3 * p33) + r_var
        y0, y1 = z[1] - h[0], z[2] - h[1]
        m2 = (s11 * y0 * y0 - 2.0 * s01 * y0 * y1 + s00 * y1 * y1) / (s00 * s11 - s01 * s01)
        # filterpy's linear update takes y = z - H x; the EKF's innovation is z - h(x), so the
        # update is given the pseudo-measurement z - h(x) + H x (y equal to round-off).
        z_lin = (y0 + (a0 * th + a3 * length), y1 + (b0 * th + b3 * length))
        self._lin = (z_lin, np.array([[a0, 0.0, 0.0, a3], [b0, 0.0, 0.0, b3]]))
        return m2

    def _fuse(self, z: list[float], r_var: float) -> None:
        assert self._lin is not None
        z_lin, jac = self._lin
        kf = self._kf
        kf.update(np.array(z_lin), R=self._eye2 * r_var, H=jac)
        # kf.x is the new array filterpy's update just made, referenced by no copy of this
        # filter: clamping it in place is safe.
        e = self.ekf_cfg
        x = kf.x
        x[2] = min(max(x[2], e.omega_min_rad_s), e.omega_max_rad_s)
        x[3] = max(x[3], MIN_LENGTH_M)
        kf.P = 0.5 * (kf.P + kf.P.T)  # keep P exactly symmetric over long runs

    def _centre(self, th: float, thd: float, length: float
                ) -> tuple[list[float], list[float]]:
        s, c = math.sin(th), math.cos(th)
        px, py, pz = self._pivot
        return ([px + length * 0.0, py + length * s, pz + length * -c],
                [0.0, length * c * thd, length * s * thd])

    def _now(self) -> list[float]:
        th, thd, _, length = self._kf.x.tolist()
        return self._centre(th, thd, length)[0]

    def _ahead(self, tau_s: float) -> tuple[list[float], list[float]]:
        th, thd, w, length = self._kf.x.tolist()
        c = math.cos(w * tau_s)
        s = math.sin(w * tau_s)
        return self._centre(th * c + thd * s / w, -th * w * s + thd * c, length)


def _check_pivots(pivots_m: np.ndarray, n: int) -> np.ndarray:
    piv = np.asarray(pivots_m, dtype=np.float64)
    try:
        piv = np.broadcast_to(piv, (n, 3))
    except ValueError:
        raise ValueError(f"pivots_m: expected shape ({n}, 3) or (3,), got {piv.shape}") from None
    if not np.all(np.isfinite(piv)):
        raise ValueError("pivots_m: must be finite")
    return piv


def _oscillator_batched(
    x: np.ndarray, dt: np.ndarray | float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact transition of th'' = -w^2 th over dt for states x (n, 4): the new (th, th_dot) and
    the Jacobian rows d(th)/d(th, th_dot, w) and d(th_dot)/d(th, th_dot, w), each (n, 3)."""
    th, thd, w = x[:, 0], x[:, 1], x[:, 2]
    wdt = w * dt
    c = np.cos(wdt)
    s = np.sin(wdt)
    s_w = s / w
    th_new = th * c + thd * s_w
    thd_new = -th * w * s + thd * c
    j0 = np.stack([c, s_w, -th * s * dt + thd * (c * dt / w - s / (w * w))], axis=1)
    j1 = np.stack([-w * s, c, -th * (s + w * c * dt) - thd * s * dt], axis=1)
    return np.stack([th_new, thd_new], axis=1), j0, j1


class BatchedPendulumEKF(BatchedTrackStatus):
    """``n`` independent :class:`PendulumEKF` filters (one per gate copy), pivots per row.

    Treat the state arrays (``x`` (n, 4), ``P`` (n, 4, 4)) as read-only; restart filters with
    :meth:`reset`, which can also move their pivots (the env knows the course's pivots)."""

    def __init__(
        self,
        pivots_m: np.ndarray,
        cfg: TrackerConfig | None = None,
        ekf_cfg: PendulumEKFConfig | None = None,
    ) -> None:
        piv = np.asarray(pivots_m, dtype=np.float64)
        if piv.ndim != 2 or piv.shape[1] != 3 or piv.shape[0] < 1:
            raise ValueError(f"pivots_m: expected shape (n >= 1, 3), got {piv.shape}")
        self.n = n = int(piv.shape[0])
        self.cfg = cfg or TrackerConfig()
        if self.cfg.dims != 3:
            raise ValueError(f"dims: the pendulum EKF tracks 3D (y-z swing), got {self.cfg.dims}")
        self.ekf_cfg = ekf_cfg or PendulumEKFConfig()
        self.gate = self.cfg.gate_2dof
        self.pivot_m = _check_pivots(piv, n).copy()
        self.x = np.zeros((n, 4))
        self.P = np.zeros((n, 4, 4))
        self._new_status()
        e = self.ekf_cfg
        self._q_diag = np.array([e.omega_noise, e.length_noise])
        self.reset()

    # -- state views ----------------------------------------------------------------------------

    @property
    def position_m(self) -> np.ndarray:
        """Current centre estimates (n, 3); rows never initialised are NaN."""
        pos, _ = self._centre(self.x)
        return self._blank_uninitialised(pos)[0]

    # -- lifecycle ------------------------------------------------------------------------------
    def reset(self, mask: np.ndarray | None = None, pivots_m: np.ndarray | None = None) -> None:
        """Restart the filters in ``mask`` (None = all). ``pivots_m`` ((n, 3) or (3,)) sets
        their pivots; rows outside the mask keep theirs."""
        m = np.ones(self.n, dtype=bool) if mask is None else np.asarray(mask, dtype=bool)
        if m.shape != (self.n,):
            raise ValueError(f"mask: expected shape ({self.n},), got {m.shape}")
        if pivots_m is not None:
            self.pivot_m[m] = _check_pivots(pivots_m, self.n)[m]
        self.x[m] = (0.0, 0.0, self.ekf_cfg.omega_init_rad_s, 1.0)
        self.P[m] = np.eye(4)
        self._reset_status(m)

    def predict(self, dt_s: float) -> None:
        dt = check_dt(dt_s)
        self.time_since_update_s += dt
        live = self.initialized
        if dt == 0.0 or not live.any():
            return
        e = self.ekf_cfg
        new, j0, j1 = _oscillator_batched(self.x, dt)
        jac = np.broadcast_to(np.eye(4), (self.n, 4, 4)).copy()
        jac[:, 0, :3] = j0
        jac[:, 1, :3] = j1
        p_new = jac @ self.P @ jac.transpose(0, 2, 1)
        qa = e.angle_accel_noise
        p_new[:, 0, 0] += qa * dt**3 / 3.0
        p_new[:, 0, 1] += qa * dt**2 / 2.0
        p_new[:, 1, 0] += qa * dt**2 / 2.0
        p_new[:, 1, 1] += qa * dt
        p_new[:, 2, 2] += e.omega_noise * dt
        p_new[:, 3, 3] += e.length_noise * dt
        if live.all():
            self.x[:, :2] = new
            self.P = p_new
        else:
            self.x[:, :2] = np.where(live[:, None], new, self.x[:, :2])
            self.P = np.where(live[:, None, None], p_new, self.P)

    def _start(self, rows: np.ndarray, zyz: np.ndarray, r_var: np.ndarray) -> None:
        e = self.ekf_cfg
        d = zyz[rows] - self.pivot_m[rows, 1:]
        length = np.maximum(np.hypot(d[:, 0], d[:, 1]), MIN_LENGTH_M)
        r = r_var[rows]
        k = int(rows.sum())
        self.x[rows] = np.stack(
            [np.arctan2(d[:, 0], -d[:, 1]), np.zeros(k), np.full(k, e.omega_init_rad_s), length],
            axis=1,
        )
        p = np.zeros((k, 4, 4))
        p[:, 0, 0] = r / length**2
        p[:, 1, 1] = e.rate_std_rad_s**2
        p[:, 2, 2] = e.omega_std_rad_s**2
        p[:, 3, 3] = r
        self.P[rows] = p
        self._started(rows)

    def update(self, z_m: np.ndarray, range_m: np.ndarray) -> np.ndarray:
        """Fuse one frame: ``z_m`` (n, 3) world frame (x is ignored: the gate swings in y-z), an
        all-NaN row = no detection; ``range_m`` (n,). Returns the (n,) int8 ``CODE_*``."""
        n = self.n
        z = np.asarray(z_m, dtype=np.float64).reshape(n, 3)
        codes, finite, r_var = self._screen(z, self._per_row(range_m))
        self.last_accepted[:] = False
        zyz = np.where(finite[:, None], z[:, 1:], 0.0)
        init = finite & ~self.initialized
        live = finite & self.initialized
        if not live.any():  # e.g. a vector env's reset frame: only fresh tracks can start
            none = np.zeros(n, dtype=bool)
            return self._conclude(codes, init, (none, none, none), zyz, r_var)

        x, p = self.x, self.P
        th, length = x[:, 0], x[:, 3]
        sn, cs = np.sin(th), np.cos(th)
        lc, ls = length * cs, length * sn
        # Innovation y = z - h(x), h = pivot + L (sin th, -cos th).
        y0 = zyz[:, 0] - (self.pivot_m[:, 1] + ls)
        y1 = zyz[:, 1] - (self.pivot_m[:, 2] - lc)
        # H = [[L c, 0, 0, s], [L s, 0, 0, -c]]: H P from rows th and L of P.
        p_th, p_len = p[:, 0, :], p[:, 3, :]
        hp0 = lc[:, None] * p_th + sn[:, None] * p_len
        hp1 = ls[:, None] * p_th - cs[:, None] * p_len
        s00 = hp0[:, 0] * lc + hp0[:, 3] * sn + r_var
        s01 = hp0[:, 0] * ls - hp0[:, 3] * cs
        s11 = hp1[:, 0] * ls - hp1[:, 3] * cs + r_var
        inv_det = 1.0 / (s00 * s11 - s01 * s01)
        i00, i01, i11 = s11 * inv_det, -s01 * inv_det, s00 * inv_det
        m2 = i00 * y0 * y0 + 2.0 * i01 * y0 * y1 + i11 * y1 * y1
        masks = self._gate(live, m2, self.gate)
        ok, _, reinit = masks
        if ok.any():
            self._kalman_step(ok, (hp0, hp1), (i00, i01, i11), (y0, y1), (sn, cs, lc, ls), r_var)
        if reinit.any():
            logger.info("%d pendulum track(s) re-initialised after gated detections", reinit.sum())
        return self._conclude(codes, init, masks, zyz, r_var)

    def _kalman_step(
        self,
        ok: np.ndarray,
        hp: tuple[np.ndarray, np.ndarray],
        s_inv: tuple[np.ndarray, np.ndarray, np.ndarray],
        y: tuple[np.ndarray, np.ndarray],
        trig: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
        r_var: np.ndarray,
    ) -> None:
        """K = (H P)' S^-1, x += K y, Joseph-form P, symmetrised; w and L clamped. Only rows in
        ``ok`` change."""
        hp0, hp1 = hp
        i00, i01, i11 = s_inv
        sn, cs, lc, ls = trig
        k0 = hp0 * i00[:, None] + hp1 * i01[:, None]  # (n, 4): K's first column
        k1 = hp0 * i01[:, None] + hp1 * i11[:, None]
        x_new = self.x + k0 * y[0][:, None] + k1 * y[1][:, None]
        # I - K H: H's only non-zero columns are th (L c, L s) and L (s, -c).
        a = np.broadcast_to(np.eye(4), (self.n, 4, 4)).copy()
        a[:, :, 0] -= k0 * lc[:, None] + k1 * ls[:, None]
        a[:, :, 3] -= k0 * sn[:, None] - k1 * cs[:, None]
        kkt = k0[:, :, None] * k0[:, None, :] + k1[:, :, None] * k1[:, None, :]
        p_new = a @ self.P @ a.transpose(0, 2, 1) + r_var[:, None, None] * kkt
        p_new = 0.5 * (p_new + p_new.transpose(0, 2, 1))
        e = self.ekf_cfg
        x_new[:, 2] = np.clip(x_new[:, 2], e.omega_min_rad_s, e.omega_max_rad_s)
        x_new[:, 3] = np.maximum(x_new[:, 3], MIN_LENGTH_M)
        if ok.all():
            self.x, self.P = x_new, p_new
        else:
            self.x = np.where(ok[:, None], x_new, self.x)
            self.P = np.where(ok[:, None, None], p_new, self.P)

    # -- prediction -----------------------------------------------------------------------------
    def _centre(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        th, thd, length = x[:, 0], x[:, 1], x[:, 3]
        sn, cs = np.sin(th), np.cos(th)
        pos = self.pivot_m.copy()
        pos[:, 1] += length * sn
        pos[:, 2] -= length * cs
        vel = np.zeros((self.n, 3))
        vel[:, 1] = length * cs * thd
        vel[:, 2] = length * sn * thd
        return pos, vel

    def predict_ahead(self, tau_s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """(pos, vel), (n, 3) each, of the centres at t + tau (scalar or (n,)); the state is not
        touched. A centre's x is its pivot's x. Rows never initialised are NaN."""
        new, _, _ = _oscillator_batched(self.x, self._per_row(tau_s))
        xa = self.x.copy()
        xa[:, :2] = new
        pos, vel = self._blank_uninitialised(*self._centre(xa))
        return pos, vel

    def relative_prediction(
        self, drone_pos_m: np.ndarray, drone_vel_m_s: np.ndarray, v_max_m_s: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """(rel_pos (n, 3), rel_vel (n, 3)) as :meth:`PendulumEKF.relative_prediction`, with
        tau = |centre now - drone| / v_max; rows never initialised are NaN."""
        drone, dvel = self._drone_rows(drone_pos_m, drone_vel_m_s)
        now, _ = self._centre(self.x)
        tau = time_to_reach_s(np.linalg.norm(now - drone, axis=1), v_max_m_s)
        pos, vel = self.predict_ahead(tau)
        return pos - drone, vel - dvel

"""The one interface the pipeline flies with, and the track management both on-board filters share.

``Tracker`` is what :class:`onboard.pipeline.Pipeline` uses: predict by a time step, fuse one
measurement (-> a ``CODE_*``), the centre now, the centre predicted to t + tau without touching
the state, the track status (initialised, coasting, lost), and a cheap independent copy for the
pipeline's shadow tick.

:class:`FilterpyTrack` is the track management around a filterpy filter, identical for the CV
filter and the pendulum EKF, and in the same order of decisions as the batched forms:
None or an all-NaN detection -> ``none``; a non-finite value or range -> ``nonfinite`` (a
negative range with a finite detection raises); the first finite one starts the track (``init``);
after that the squared Mahalanobis distance y' S^-1 y is gated against the chi-square quantile:
inside -> the filterpy update (``ok``); outside -> ``gated``, and the
``max_consecutive_rejects + 1``-th gated detection in a row restarts the track from it
(``reinit``: the gate really did jump: a new lock, a mis-ordered gate or a long dropout).
Refused detections leave the state untouched.

filterpy quirk the copy relies on: ``KalmanFilter`` rebinds ``x``, ``P`` and its other arrays on
every predict and update and never writes into them, so a shallow copy of the filter object is
independent of the original. The filters here keep that rule: they assign new arrays, and write
only into an array filterpy created in the same step (which no copy can hold yet).
"""

from __future__ import annotations

import logging
import math
from typing import Any, Protocol, Self

import numpy as np

from onboard.estimation import config as est
from onboard.estimation.config import TrackerConfig, TrackerError, check_dt

logger = logging.getLogger("onboard.estimation")


class Tracker(Protocol):
    """One gate's filter, on board (world / NED course frame)."""

    initialized: bool
    time_since_update_s: float

    def predict(self, dt_s: float) -> None: ...

    def update(self, z_m: Any, range_m: float | None = None) -> int: ...

    @property
    def position_m(self) -> np.ndarray: ...

    def predict_ahead(self, tau_s: float) -> tuple[np.ndarray, np.ndarray]: ...

    def relative_prediction(self, drone_pos_m: Any, drone_vel_m_s: Any, v_max_m_s: float
                            ) -> tuple[np.ndarray, np.ndarray]: ...

    @property
    def coasting(self) -> bool: ...

    @property
    def lost(self) -> bool: ...

    def copy(self) -> Self: ...


def shallow_copy(obj: Any) -> Any:
    """A new instance sharing ``obj``'s attribute values (``copy.copy`` without the reduce
    protocol: a few times cheaper, which matters in the pipeline's per-tick shadow copy)."""
    out = object.__new__(type(obj))
    out.__dict__.update(obj.__dict__)
    return out


class FilterpyTrack:
    """Track management around a filterpy filter ``self._kf`` (see the module docstring).

    Subclasses set ``cfg``, ``gate`` (the Mahalanobis^2 threshold), ``z_len`` (how many
    measurement values are read) and implement ``_start``, ``_propagate``, ``_mahalanobis2``,
    ``_fuse``, ``_now`` and ``_ahead``."""

    cfg: TrackerConfig
    gate: float
    z_len: int
    _kf: Any

    def _reset_status(self) -> None:
        self.initialized = False
        self.time_since_update_s = math.inf
        self.mahalanobis2 = math.nan
        self.rejects = 0
        self.last_accepted = False

    def _started(self) -> None:
        self.initialized = True
        self.time_since_update_s = 0.0
        self.rejects = 0
        self.last_accepted = True

    @property
    def x(self) -> np.ndarray:
        return np.array(self._kf.x, dtype=np.float64).reshape(-1)

    @property
    def P(self) -> np.ndarray:
        return np.array(self._kf.P, dtype=np.float64)

    @property
    def lost(self) -> bool:
        return (not self.initialized) or self.time_since_update_s > self.cfg.max_coast_s

    @property
    def coasting(self) -> bool:
        """Initialised, not lost, but the latest update brought no accepted measurement."""
        return self.initialized and not self.last_accepted and not self.lost

    def copy(self) -> Self:
        out = shallow_copy(self)
        out._kf = shallow_copy(self._kf)
        return out

    def predict(self, dt_s: float) -> None:
        dt = check_dt(dt_s)
        self.time_since_update_s += dt
        if self.initialized and dt > 0.0:
            self._propagate(dt)

    def update(self, z_m: Any, range_m: float | None = None) -> int:
        """Fuse one world-frame detection (at least ``z_len`` values; extra ones are ignored)
        at ``range_m`` (None: unknown, the zero-range noise). Returns a ``CODE_*``.

        The checks run on plain floats: numpy's per-call overhead on 3-vectors would cost more
        than the filter's own update."""
        self.last_accepted = False
        self.mahalanobis2 = math.nan
        if z_m is None:
            return est.CODE_NONE
        if len(z_m) < self.z_len:
            raise ValueError(f"z_m: expected at least {self.z_len} values, got {len(z_m)}")
        z = [float(z_m[i]) for i in range(self.z_len)]
        if all(map(math.isnan, z)):
            return est.CODE_NONE
        rng = 0.0 if range_m is None else float(range_m)
        if not (math.isfinite(rng) and all(map(math.isfinite, z))):
            return est.CODE_NONFINITE
        if rng < 0.0:
            raise ValueError("range_m: must be >= 0 where a detection is given")
        sigma = self.cfg.meas_noise_m + self.cfg.meas_noise_per_m * rng
        r_var = sigma * sigma
        if not self.initialized:
            self._start(z, r_var)
            return est.CODE_INIT
        m2 = self._mahalanobis2(z, r_var)
        self.mahalanobis2 = m2
        if m2 > self.gate:
            if self.rejects >= self.cfg.max_consecutive_rejects:
                logger.info("track re-initialised after %d gated detections", self.rejects)
                self._start(z, r_var)
                return est.CODE_REINIT
            self.rejects += 1
            return est.CODE_GATED
        self._fuse(z, r_var)
        self.rejects = 0
        self.time_since_update_s = 0.0
        self.last_accepted = True
        return est.CODE_OK

    def update_relative(self, rel_m: Any, drone_pos_m: Any) -> int:
        """A detection as gate minus drone (world axes): z = drone + rel, range = |rel|."""
        rel = np.asarray(rel_m, dtype=np.float64).reshape(-1)
        drone = np.asarray(drone_pos_m, dtype=np.float64).reshape(-1)
        rng = float(np.linalg.norm(rel))
        return self.update(drone[: rel.shape[0]] + rel, rng if math.isfinite(rng) else math.inf)

    def relative_prediction(self, drone_pos_m: Any, drone_vel_m_s: Any, v_max_m_s: float
                            ) -> tuple[np.ndarray, np.ndarray]:
        """(rel_pos (3,), rel_vel (3,)): the centre predicted at t + tau minus the drone now,
        with tau = |centre now - drone| / v_max (``contract.time_to_reach_s``) over the tracked
        axes; untracked axes are 0. Plain floats inside, as in ``update``."""
        if not self.initialized:
            raise TrackerError("relative_prediction: no detection yet")
        drone = [float(v) for v in drone_pos_m]
        dvel = [float(v) for v in drone_vel_m_s]
        now = self._now()
        d = len(now)
        tau = math.sqrt(sum((now[i] - drone[i]) ** 2 for i in range(d))) / v_max_m_s
        pos, vel = self._ahead(tau)
        rel_pos = [0.0, 0.0, 0.0]
        rel_vel = [0.0, 0.0, 0.0]
        for i in range(d):
            rel_pos[i] = pos[i] - drone[i]
            rel_vel[i] = vel[i] - dvel[i]
        return np.array(rel_pos), np.array(rel_vel)

    # -- the filter's own parts ------------------------------------------------------------------
    def _start(self, z: list[float], r_var: float) -> None:
        raise NotImplementedError

    def _propagate(self, dt: float) -> None:
        raise NotImplementedError

    def _mahalanobis2(self, z: list[float], r_var: float) -> float:
        """y' S^-1 y of the innovation y = z - h(x), S = H P H' + R."""
        raise NotImplementedError

    def _fuse(self, z: list[float], r_var: float) -> None:
        raise NotImplementedError

    def _now(self) -> list[float]:
        """The centre now, as floats."""
        raise NotImplementedError

    def _ahead(self, tau_s: float) -> tuple[list[float], list[float]]:
        """(pos, vel) at t + tau, as floats."""
        raise NotImplementedError

    @property
    def position_m(self) -> np.ndarray:
        """The current centre estimate (``dims`` values)."""
        return np.array(self._now())

    def predict_ahead(self, tau_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(pos, vel) of the centre at t + tau; the state is not touched."""
        if not self.initialized:
            raise TrackerError("predict_ahead: no detection yet")
        pos, vel = self._ahead(float(tau_s))
        return np.array(pos), np.array(vel)


class BatchedTrackStatus:
    """Track status and track management of N filters, shared by the batched CV tracker and the
    batched EKF (the same order of decisions as :class:`FilterpyTrack`, row by row).

    Subclasses set ``n``, ``cfg`` and implement ``_start(rows, z, r_var)``."""

    n: int
    cfg: TrackerConfig
    initialized: np.ndarray
    last_accepted: np.ndarray
    time_since_update_s: np.ndarray
    rejects: np.ndarray
    mahalanobis2: np.ndarray

    def _start(self, rows: np.ndarray, z: np.ndarray, r_var: np.ndarray) -> None:
        raise NotImplementedError

    def _new_status(self) -> None:
        n = self.n
        self.initialized = np.zeros(n, dtype=bool)
        self.time_since_update_s = np.full(n, math.inf)
        self.rejects = np.zeros(n, dtype=np.int64)
        self.mahalanobis2 = np.full(n, math.nan)
        self.last_accepted = np.zeros(n, dtype=bool)

    def _reset_status(self, m: Any) -> None:
        self.initialized[m] = False
        self.time_since_update_s[m] = math.inf
        self.rejects[m] = 0
        self.mahalanobis2[m] = math.nan
        self.last_accepted[m] = False

    def _started(self, rows: Any) -> None:
        self.initialized[rows] = True
        self._accepted(rows)

    def _accepted(self, rows: Any) -> None:
        self.time_since_update_s[rows] = 0.0
        self.rejects[rows] = 0
        self.last_accepted[rows] = True

    @property
    def lost(self) -> np.ndarray:
        return ~self.initialized | (self.time_since_update_s > self.cfg.max_coast_s)

    @property
    def coasting(self) -> np.ndarray:
        return self.initialized & ~self.last_accepted & ~self.lost

    def _per_row(self, values: Any) -> np.ndarray:
        """A scalar or (n,) as a read-only (n,) float64 array."""
        return np.broadcast_to(np.asarray(values, dtype=np.float64), (self.n,))

    def _blank_uninitialised(self, *arrays: np.ndarray) -> tuple[np.ndarray, ...]:
        """The (n, k) arrays with the rows of filters that never had a detection set to NaN."""
        for a in arrays:
            a[~self.initialized] = math.nan
        return arrays

    def _drone_rows(self, drone_pos_m: Any, drone_vel_m_s: Any) -> tuple[np.ndarray, np.ndarray]:
        """The drone's position and velocity as (n, 3) each (one row per filter)."""
        drone = np.asarray(drone_pos_m, dtype=np.float64).reshape(self.n, 3)
        dvel = np.asarray(drone_vel_m_s, dtype=np.float64).reshape(self.n, 3)
        return drone, dvel

    def _screen(self, z: np.ndarray, rng: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(codes, finite, r_var) of a frame before the gate: ``none`` for an all-NaN row,
        ``nonfinite`` for every row not finite (the finite rows' codes are set by
        :meth:`_conclude`), the measurement variance (1.0 on rows not finite). A negative range
        with a finite detection raises. Clears ``mahalanobis2``."""
        none = np.isnan(z).all(axis=1)
        finite = np.isfinite(z).all(axis=1) & np.isfinite(rng)
        if np.any(rng[finite] < 0.0):
            raise ValueError("range_m: must be >= 0 where a detection is given")
        codes = np.full(self.n, est.CODE_NONFINITE, dtype=np.int8)
        codes[none] = est.CODE_NONE
        self.mahalanobis2[:] = math.nan
        r_var = np.where(finite, self.cfg.meas_var_m2(np.where(finite, rng, 0.0)), 1.0)
        return codes, finite, r_var

    def _gate(self, live: np.ndarray, m2: np.ndarray, gate: float
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ok, gated, reinit) of the live rows, given their Mahalanobis^2 ``m2``."""
        self.mahalanobis2[live] = m2[live]
        outside = live & (m2 > gate)
        reinit = outside & (self.rejects >= self.cfg.max_consecutive_rejects)
        return live & ~outside, outside & ~reinit, reinit

    def _conclude(self, codes: np.ndarray, init: np.ndarray, masks: tuple, z: np.ndarray,
                  r_var: np.ndarray) -> np.ndarray:
        """After the Kalman step of the ``ok`` rows: the status of each row, the (re)started
        tracks from ``z``, and the codes. ``masks`` is :meth:`_gate`'s (ok, gated, reinit)."""
        ok, gated, reinit = masks
        self._accepted(ok)
        self.rejects[gated] += 1
        restart = init | reinit
        if restart.any():
            self._start(restart, z, r_var)
        codes[ok] = est.CODE_OK
        codes[init] = est.CODE_INIT
        codes[gated] = est.CODE_GATED
        codes[reinit] = est.CODE_REINIT
        return codes

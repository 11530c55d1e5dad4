"""Settings, status codes and errors shared by every tracker form (on board and training)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: chi-square 0.999 quantiles by degrees of freedom (scipy is not an onboard dependency).
CHI2_999 = {1: 10.827566170662733, 2: 13.815510557964274, 3: 16.266236196238125}

# Status codes of one update, one per filter (the batched forms return them as int8 arrays).
CODE_NONE = 0  # no detection this frame (None, or an all-NaN row)
CODE_OK = 1  # accepted
CODE_INIT = 2  # first finite measurement: the track starts here
CODE_NONFINITE = 3  # inf, or a partly NaN row, or a non-finite range: refused, state untouched
CODE_GATED = 4  # an outlier, outside the Mahalanobis gate: refused, state untouched
CODE_REINIT = 5  # one gated measurement too many: track restarted from it
CODE_NAMES = ("none", "ok", "init", "nonfinite", "gated", "reinit")

#: The pendulum's rod length is kept above this: th = atan2(...) and r / L^2 stay defined.
MIN_LENGTH_M = 1e-3


class TrackerError(RuntimeError):
    """A tracker was asked for something it cannot give (e.g. a prediction before any detection)."""


def code_name(code: int) -> str:
    """``CODE_*`` -> its name in :data:`CODE_NAMES` (what the flight log records)."""
    return CODE_NAMES[int(code)]


def check_dt(dt_s: float) -> float:
    dt = float(dt_s)
    if not math.isfinite(dt) or dt < 0.0:
        raise ValueError(f"dt_s: must be finite and >= 0, got {dt_s!r}")
    return dt


def _check_positive(name: str, value: float, hi: float = math.inf, allow_zero: bool = False) -> None:
    ok = math.isfinite(value) and (value >= 0.0 if allow_zero else value > 0.0) and value <= hi
    if not ok:
        lo = "[0" if allow_zero else "(0"
        raise ValueError(f"{name}: must be in {lo}, {hi}], got {value!r}")


@dataclass(frozen=True)
class TrackerConfig:
    """Noise and track-management settings shared by every tracker kind."""

    dims: int = 3  # 2 or 3 spatial axes tracked (2D envs use 2: x, y)
    # q and the initial velocity std are tuned for the default course's swinging gates
    # (docs/onboard.md, "Estimation"): a slow, almost position-only smoother predicts best at
    # t + tau there.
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
        """The Mahalanobis^2 threshold of the CV filter (``dims`` degrees of freedom)."""
        return CHI2_999[self.dims] if self.gate_chi2 is None else float(self.gate_chi2)

    @property
    def gate_2dof(self) -> float:
        """The threshold of the pendulum EKF, which measures (y, z) only."""
        return CHI2_999[2] if self.gate_chi2 is None else float(self.gate_chi2)

    def meas_var_m2(self, range_m: float | np.ndarray) -> float | np.ndarray:
        """Per-axis measurement variance at a range."""
        return (self.meas_noise_m + self.meas_noise_per_m * range_m) ** 2


@dataclass(frozen=True)
class PendulumEKFConfig:
    """Priors and process noise of the pendulum EKF (state [th, th_dot, w, L])."""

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


#: CV settings. The defaults are the setting tuned for the default course's swinging gates: with
#: tau up to 2.7 s a pendulum's curvature makes any velocity noise or lag cost more than it gains,
#: so the best CV filter is a slow, almost position-only smoother. ``FAST_CV`` tracks fast
#: manoeuvres but predicts worse than the raw detection there.
SWINGING_GATE_CV = TrackerConfig(accel_noise_m_s2=0.03, init_vel_std_m_s=0.05)
FAST_CV = TrackerConfig(accel_noise_m_s2=1.5, init_vel_std_m_s=1.5)

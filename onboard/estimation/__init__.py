"""Gate estimation: one :class:`Tracker` interface, two forms per filter.

On board (one filter per gate, what :class:`onboard.pipeline.Pipeline` flies with): filterpy,
:class:`CVTracker` and :class:`PendulumEKF` (``KalmanFilter``, given the linearised model).
Training (N filters in numpy, for the vector envs): :class:`BatchedTracker` and
:class:`BatchedPendulumEKF`. Each batched form equals its filterpy form to round-off
(tests/onboard/test_estimator_equivalence.py), so a policy flies on the estimator it was
trained with.
"""

from __future__ import annotations

from typing import Any, Literal

from onboard.estimation.config import (
    CHI2_999,
    CODE_GATED,
    CODE_INIT,
    CODE_NAMES,
    CODE_NONE,
    CODE_NONFINITE,
    CODE_OK,
    CODE_REINIT,
    FAST_CV,
    SWINGING_GATE_CV,
    PendulumEKFConfig,
    TrackerConfig,
    TrackerError,
    code_name,
)
from onboard.estimation.cv import BatchedTracker, CVTracker
from onboard.estimation.pendulum import BatchedPendulumEKF, PendulumEKF
from onboard.estimation.tracker import Tracker

TrackerKind = Literal["cv", "pendulum_ekf"]


def make_tracker(
    kind: TrackerKind | str = "cv",
    cfg: TrackerConfig | None = None,
    pivot_m: Any = None,
    ekf_cfg: PendulumEKFConfig | None = None,
) -> CVTracker | PendulumEKF:
    """An on-board tracker: ``"cv"`` (no pivot needed) or ``"pendulum_ekf"`` (needs the pivot
    and 3D tracking)."""
    if kind == "cv":
        return CVTracker(cfg)
    if kind == "pendulum_ekf":
        if pivot_m is None:
            raise ValueError("pivot_m: the pendulum EKF needs the gate's pivot (course.gates[i])")
        return PendulumEKF(pivot_m, cfg, ekf_cfg)
    raise ValueError(f"kind: must be 'cv' or 'pendulum_ekf', got {kind!r}")


__all__ = [
    "CHI2_999", "CODE_GATED", "CODE_INIT", "CODE_NAMES", "CODE_NONE", "CODE_NONFINITE", "CODE_OK",
    "CODE_REINIT", "FAST_CV", "SWINGING_GATE_CV", "BatchedPendulumEKF", "BatchedTracker",
    "CVTracker", "PendulumEKF", "PendulumEKFConfig", "Tracker", "TrackerConfig", "TrackerError",
    "TrackerKind", "code_name", "make_tracker",
]

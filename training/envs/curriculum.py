"""Training-side hooks on the v1 core (``GatesCore``) for vecppo's fast-swing options: an ω
curriculum and a view potential. Neither changes the task: the curriculum only narrows the
training episodes' swing range, and ``view_ratio`` reads true state for shaping only, never for
an observation (docs/training.md, "Fast swings")."""

from __future__ import annotations

import numpy as np

from training.envs.core import FOV_NEAR_FIELD_M, GatesCore
from training.envs.sampling import SWING_FIELDS


def set_omega_high(core: GatesCore, hi_rad_s: float) -> None:
    """New episodes draw every gate's ω from [its low end, ``hi_rad_s``] (same random numbers,
    only the mapping's upper end moves). A fixed ``omega_rad_s`` draws no ω, so it is left
    alone."""
    s = core._sampler
    if core.cfg.omega_rad_s is not None or not s.dynamic:
        return
    k = SWING_FIELDS.index("omega_rad_s")
    s.swing_hi[k] = np.maximum(s.swing_lo[k], np.full(core.n_gates, float(hi_rad_s)))


def view_ratio(core: GatesCore) -> np.ndarray:
    """How far off the camera axis the target's true centre is, (N,): max(|y| / (x tan_h),
    |z| / (x tan_v)) of the target relative to the drone, 1 at the FOV's edge, capped at 2
    (behind the drone as well); 0 inside ``FOV_NEAR_FIELD_M``, where the FOV rule does not
    apply. Privileged (true state): for training-side shaping only, never an observation."""
    idx = core._arange
    rel = core.rel_true_m[idx, core.target]
    x = np.maximum(rel[:, 0], 1e-6)
    ratio = np.maximum(np.abs(rel[:, 1]) / (x * core._tan_h),
                       np.abs(rel[:, 2]) / (x * core._tan_v))
    ratio = np.where(rel[:, 0] > 0.0, np.minimum(ratio, 2.0), 2.0)
    return np.where(core._dist_true_m[idx, core.target] > FOV_NEAR_FIELD_M, ratio, 0.0)

"""The training-side ω range (``omega_range_rad_s``): gates swing at speeds drawn from it instead
of the course's, a run records it, and held-out evaluation stays on the course's range."""

from __future__ import annotations

import numpy as np
import pytest

from training.envs import GatesVecEnv
from training.train import TrainConfig, TrainError, resolved_config


def _reset(n: int = 400, **options) -> GatesVecEnv:
    venv = GatesVecEnv(num_envs=n, dims="3d", **options)
    venv.seed(11)
    venv.reset()
    return venv


def test_gates_swing_at_speeds_drawn_from_the_range():
    course_range = _reset().core.gates.omega_rad_s
    fast = _reset(omega_range_rad_s=[1.5, 2.2])
    w = fast.core.gates.omega_rad_s
    assert course_range.max() <= 0.90 and w.min() >= 1.5 and w.max() <= 2.2
    assert np.ptp(w) > 0.5  # drawn across the range, not a constant
    assert fast.config.omega_range_rad_s == (1.5, 2.2)
    # The same random numbers as without the option: only ω's mapping changes.
    base = _reset()
    np.testing.assert_array_equal(fast.core.gates.amplitude_rad, base.core.gates.amplitude_rad)
    np.testing.assert_array_equal(fast.core.pos_m, base.core.pos_m)
    np.testing.assert_allclose((w - 1.5) / 0.7, (course_range - 0.45) / 0.45, atol=1e-12)


def test_a_fixed_omega_still_wins_over_the_range():
    w = _reset(n=20, omega_range_rad_s=[1.5, 2.2], omega_rad_s=0.6).core.gates.omega_rad_s
    assert np.all(w == 0.6)


@pytest.mark.parametrize("bad", [[2.2, 0.45], [0.0, 11.0], [1.0], "fast", [-0.1, 1.0]])
def test_bad_ranges_are_refused(bad):
    with pytest.raises(ValueError, match="omega_range_rad_s"):
        GatesVecEnv(num_envs=1, dims="3d", omega_range_rad_s=bad)


def test_a_run_records_the_range_and_a_default_run_does_not():
    cfg = TrainConfig(algo="vecppo", scenario="3d-RSP_DG-continuous", steps=1000,
                      omega_range_rad_s=(0.45, 2.2))
    assert resolved_config(cfg, 0)[0]["env_kwargs"]["omega_range_rad_s"] == [0.45, 2.2]
    plain = TrainConfig(algo="vecppo", scenario="3d-RSP_DG-continuous", steps=1000)
    assert "omega_range_rad_s" not in resolved_config(plain, 0)[0]["env_kwargs"]
    for bad in ((2.2,), (2.2, 0.45), (0.45, 12.0)):
        with pytest.raises(TrainError, match="omega_range_rad_s"):
            TrainConfig(algo="vecppo", scenario="3d-RSP_DG-continuous", omega_range_rad_s=bad)

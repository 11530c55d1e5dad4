"""The contract's per-tick scalar paths against the batched functions the envs use, bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard import contract
from onboard.contract import THESIS_SCENARIOS, ContractError, Scenario


def _values(rng: np.random.Generator, k: int) -> np.ndarray:
    v = rng.standard_normal(k) * 10.0 ** rng.uniform(-3, 2.5, k)
    v[rng.uniform(size=k) < 0.1] = 0.0
    return v


@pytest.mark.parametrize("sc", THESIS_SCENARIOS, ids=lambda s: s.name)
def test_observation_scalar_equals_observation(sc: Scenario) -> None:
    rng = np.random.default_rng(0)
    for _ in range(2000):
        rp, rv = _values(rng, 3), _values(rng, 3)
        want = contract.observation(sc, rp, rv)
        got = contract.observation_scalar(sc, rp.tolist(), rv.tolist())
        assert got.dtype == want.dtype and got.shape == want.shape
        assert np.array_equal(got, want)


def test_observation_scalar_refuses_what_observation_refuses() -> None:
    sc = Scenario("3d", "dynamic")
    with pytest.raises(ContractError, match="non-finite"):
        contract.observation_scalar(sc, [math.nan, 0.0, 0.0], [0.0, 0.0, 0.0])
    with pytest.raises(ContractError, match="non-finite"):
        contract.observation_scalar(sc, [1.0, 0.0, 0.0], [0.0, math.inf, 0.0])
    with pytest.raises(ContractError, match="rel_vel_m_s"):
        contract.observation_scalar(sc, [1.0, 0.0, 0.0], None)
    with pytest.raises(ContractError, match="rel_pos_m"):
        contract.observation_scalar(sc, [1.0, 0.0], [0.0, 0.0, 0.0])
    # a static-gate scenario ignores the velocity, as the batched function does
    static = Scenario("3d", "static")
    assert contract.observation_scalar(static, [20.0, 0.0, 0.0]).tolist() == [1.0, 0.0, 0.0]


@pytest.mark.parametrize("sc", THESIS_SCENARIOS, ids=lambda s: s.name)
def test_action_to_velocity_scalar_equals_action_to_velocity(sc: Scenario) -> None:
    rng = np.random.default_rng(1)
    for _ in range(2000):
        if sc.actions == "discrete":
            a = [int(rng.integers(0, sc.act_dim))]
            want = contract.action_to_velocity(sc, a[0])
        else:
            a32 = (_values(rng, sc.n_dims) * 0.3).astype(np.float32)
            if rng.uniform() < 0.05:
                a32[:] = 1e-8  # below MIN_ACTION_NORM: stop
            if rng.uniform() < 0.05:
                a32[0] = np.nan
            a = [float(x) for x in a32]
            want = contract.action_to_velocity(sc, a32, 3.0)
        got = contract.action_to_velocity_scalar(sc, a, 3.0)
        assert isinstance(got, tuple) and len(got) == 3
        assert list(got) == want.tolist()

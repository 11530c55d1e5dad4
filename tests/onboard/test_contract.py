from __future__ import annotations

import numpy as np
import pytest

from onboard import contract as k
from onboard.contract import ContractError, Scenario


def test_eight_thesis_scenarios_with_their_layouts() -> None:
    assert len(k.THESIS_SCENARIOS) == 8
    layouts = {(s.dims, s.gates): s.obs_layout for s in k.THESIS_SCENARIOS}
    assert layouts[("2d", "static")] == ("x", "y")
    assert layouts[("2d", "dynamic")] == ("x", "y", "vy")
    assert layouts[("3d", "static")] == ("x", "y", "z")
    assert layouts[("3d", "dynamic")] == ("x", "y", "z", "vy", "vz")
    assert {s.actions for s in k.THESIS_SCENARIOS if s.dims == "2d"} == {"discrete"}
    assert {s.name for s in k.THESIS_SCENARIOS} == {
        f"{d}-{p}_{g}-{a}"
        for d, a in (("2d", "discrete"), ("3d", "continuous"))
        for p in ("FSP", "RSP")
        for g in ("SG", "DG")
    }


def test_scenario_names_round_trip_and_bad_values_are_named() -> None:
    for s in (*k.THESIS_SCENARIOS, Scenario("2d", "dynamic", "random", "continuous")):
        assert Scenario.from_name(s.name) == s
    with pytest.raises(ContractError, match="gates: must be"):
        Scenario(gates="swinging")  # type: ignore[arg-type]
    with pytest.raises(ContractError, match="3D scenarios are continuous"):
        Scenario(dims="3d", actions="discrete")
    with pytest.raises(ContractError, match=r"expected e\.g\."):
        Scenario.from_name("RSP_DG")


def test_observation_scales_clips_and_refuses_nan() -> None:
    s = Scenario("3d", "dynamic", "random")
    obs = k.observation(s, np.array([10.0, -2.0, 100.0]), np.array([0.0, 2.5, -50.0]))
    assert obs.dtype == np.float32
    np.testing.assert_allclose(obs, [0.5, -0.1, 1.0, 0.5, -1.0])
    with pytest.raises(ContractError, match="non-finite"):
        k.observation(s, np.array([np.nan, 0, 0]), np.zeros(3))
    with pytest.raises(ContractError, match="need the relative velocity"):
        k.observation(s, np.zeros(3))
    s2 = Scenario("2d", "dynamic", "fixed", "discrete")
    np.testing.assert_allclose(k.observation(s2, np.array([4.0, 2.0, 9.0]), np.array([0, 1.0, 9])),
                               [0.2, 0.1, 0.2])


def test_continuous_action_is_a_direction_at_v_max() -> None:
    s = Scenario("3d", "dynamic", "random")
    v = k.action_to_velocity(s, np.array([0.1, 0.0, 0.0]))
    np.testing.assert_allclose(v, [k.V_MAX_M_S, 0, 0])
    v = k.action_to_velocity(s, np.array([1.0, 1.0, 0.0]))
    assert np.linalg.norm(v) == pytest.approx(k.V_MAX_M_S)
    # out of range is clipped first, non-finite and near-zero mean stop
    np.testing.assert_allclose(
        k.action_to_velocity(s, np.array([5.0, 5.0, 0.0])), k.action_to_velocity(s, [1, 1, 0])
    )
    np.testing.assert_array_equal(k.action_to_velocity(s, np.array([np.nan, 1, 0])), np.zeros(3))
    np.testing.assert_array_equal(k.action_to_velocity(s, np.zeros(3)), np.zeros(3))
    s2 = Scenario("2d", "static", "fixed", "continuous")
    v2 = k.action_to_velocity(s2, np.array([0.0, -1.0]))
    np.testing.assert_allclose(v2, [0, -k.V_MAX_M_S, 0])


def test_discrete_moves() -> None:
    s = Scenario("2d", "static", "fixed", "discrete")
    vs = k.action_to_velocity_batch(s, np.arange(4))
    np.testing.assert_allclose(
        vs / k.V_MAX_M_S, [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]]
    )
    with pytest.raises(ContractError, match="must be in"):
        k.action_to_velocity(s, 4)


def test_metadata_carries_version_and_constants() -> None:
    md = k.metadata(Scenario())
    assert md["kfrl.contract_version"] == k.CONTRACT_VERSION
    assert md["kfrl.scenario"] == "3d-RSP_DG-continuous"
    assert float(md["kfrl.v_max_m_s"]) == k.V_MAX_M_S
    assert k.time_to_reach_s(6.0) == pytest.approx(6.0 / k.V_MAX_M_S)

"""Contract v2 (onboard/contract_v2.py): gate-frame observations and actions, and the yaw rule,
against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard import contract_v2 as c2
from onboard.contract import ContractError


def _R(heading_deg: float, tilt_deg: float = 0.0) -> np.ndarray:
    return c2.gate_rotation(math.radians(heading_deg), math.radians(tilt_deg))[None]


def _obs(R, rel, vel=(0, 0, 0), nxt=(0, 0, 0), nrm=(1, 0, 0), last=False):
    a = [np.array([v], dtype=np.float64) for v in (rel, vel, nxt, nrm)]
    return c2.observation_batch(R, *a, np.array([last]))[0]


def test_gate_facing_east_seen_straight_ahead() -> None:
    # A gate facing east, 10 m east and 2 m south of the drone, 1 m up. Flying east, the right
    # hand points south: the gate frame's +y.
    obs = _obs(_R(90), (-2.0, 10.0, -1.0))
    assert obs[:3] == pytest.approx([10 / 20, 2 / 20, -1 / 20], abs=1e-7)
    assert obs.dtype == np.float32 and obs.shape == (c2.OBS_DIM,)


def test_north_gate_is_the_v1_frame() -> None:
    rel, vel = (4.0, -1.5, 0.5), (-3.0, 0.2, 1.0)
    obs = _obs(_R(0), rel, vel)
    assert obs[:3] == pytest.approx(np.array(rel) / 20, abs=1e-7)
    assert obs[3:6] == pytest.approx(np.array(vel) / 5, abs=1e-7)


def test_next_gate_relative_pose_and_last_flag() -> None:
    # Target faces north; the next gate is 8 m north and 8 m east of it, facing east.
    n_east = (0.0, 1.0, 0.0)
    obs = _obs(_R(0), (5, 0, 0), nxt=(8.0, 8.0, 0.0), nrm=n_east)
    assert obs[6:9] == pytest.approx([0.4, 0.4, 0.0], abs=1e-7)
    assert obs[9:12] == pytest.approx([0.0, 1.0, 0.0], abs=1e-7)
    assert obs[12] == 0.0
    # Seen from a target facing east, the same next gate is 8 m ahead and 8 m to the left.
    obs = _obs(_R(90), (0, 5, 0), nxt=(-8.0, 8.0, 0.0), nrm=n_east)
    assert obs[6:9] == pytest.approx([0.4, 0.4, 0.0], abs=1e-7)
    assert obs[9:12] == pytest.approx([1.0, 0.0, 0.0], abs=1e-7)
    # The last gate: next-gate fields zero (even if NaN is passed), flag set.
    obs = _obs(_R(90), (0, 5, 0), nxt=(math.nan,) * 3, nrm=(math.nan,) * 3, last=True)
    assert obs[6:12].tolist() == [0.0] * 6 and obs[12] == 1.0


def test_tilted_gate_frame() -> None:
    # A gate facing north, tilted up 30 deg: its normal is (cos 30, 0, -sin 30). A point along the
    # normal 10 m away is straight ahead in the gate frame.
    t = math.radians(30)
    obs = _obs(_R(0, 30), (10 * math.cos(t), 0.0, -10 * math.sin(t)))
    assert obs[:3] == pytest.approx([0.5, 0.0, 0.0], abs=1e-7)


def test_action_is_in_the_gate_frame() -> None:
    v = c2.action_to_velocity_batch(_R(90), np.array([[1.0, 0.0, 0.0]]), 3.0)
    assert v[0] == pytest.approx([0.0, 3.0, 0.0], abs=1e-12)
    v = c2.action_to_velocity_batch(_R(90), np.array([[0.0, 1.0, 0.0]]), 3.0)  # right = south
    assert v[0] == pytest.approx([-3.0, 0.0, 0.0], abs=1e-12)
    v = c2.action_to_velocity_batch(np.repeat(_R(45), 2, axis=0),
                                    np.array([[0.0, 0.0, 0.0], [math.nan, 1.0, 0.0]]), 3.0)
    assert v.tolist() == [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]  # stop; non-finite = stop


def test_yaw_rule_turns_at_most_the_rate_limit_the_short_way() -> None:
    step = c2.YAW_RATE_MAX_RAD_S * 0.05
    # Target due east, yaw north: one step of the limit towards it.
    y = c2.yaw_setpoint_rad(0.0, np.array([[0.0, 10.0, 0.0]]), 0.0, 0.05)
    assert y[0] == pytest.approx(step)
    # Already nearly there: lands on the bearing exactly.
    y = c2.yaw_setpoint_rad(math.pi / 2 - 0.01, np.array([[0.0, 10.0, 0.0]]), 0.0, 0.05)
    assert y[0] == pytest.approx(math.pi / 2)
    # Across +-pi: yaw 170 deg, target at -170 deg turns +, through 180.
    y = c2.yaw_setpoint_rad(math.radians(170), np.array([[-10.0, -1.7632698, 0.0]]), 0.0, 0.05)
    assert math.degrees(c2.wrap_rad(y[0] - math.radians(170))) == pytest.approx(4.5, abs=1e-6)
    # Near the target, it faces the gate's heading instead of the bearing.
    y = c2.yaw_setpoint_rad(0.3, np.array([[0.2, 0.5, 0.0]]), 0.3, 0.05)
    assert y[0] == pytest.approx(0.3)


def test_bad_shapes_and_non_finite_refused() -> None:
    with pytest.raises(ContractError, match="rel_pos_m"):
        c2.observation_batch(_R(0), np.zeros((1, 2)), np.zeros((1, 3)), np.zeros((1, 3)),
                             np.zeros((1, 3)), np.array([False]))
    with pytest.raises(ContractError, match="non-finite"):
        _obs(_R(0), (math.inf, 0, 0))


def test_metadata_names_the_v2_contract() -> None:
    md = c2.metadata("3d-random_course-continuous", "random")
    assert md["kfrl.contract_version"] == "kfrl-contract/2"
    assert md["kfrl.obs_dim"] == "13" and md["kfrl.yaw_rule"] == "face_target"

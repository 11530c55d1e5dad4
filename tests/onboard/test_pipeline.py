"""The pure pipeline: target selection, observation via the contract, the pose history."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard import contract
from onboard.course import load_course
from onboard.params import VelocityLimits
from onboard.pipeline import Measurement, Pipeline, PoseHistory, nominal_centre
from onboard.safety import Safety, SafetyConfig

COURSE = load_course(None)
SC = contract.Scenario("3d", "dynamic", "random", "continuous")


class Pursuit:
    """action = obs[0:3], what the pursuit ONNX model does, without onnxruntime."""

    def __init__(self) -> None:
        self.seen: list[np.ndarray] = []

    def act(self, obs: np.ndarray) -> np.ndarray:
        self.seen.append(obs.copy())
        return obs[:3].copy()


class NanPolicy:
    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.full(3, np.nan, dtype=np.float32)


def _pipeline(policy=None) -> Pipeline:
    lim = VelocityLimits(5.0, 3.0, 1.5, 3.0)
    return Pipeline(COURSE, SC, policy or Pursuit(),
                    Safety(SafetyConfig.from_box(COURSE.world, lim, 3.0)))


def _meas(gi: int, t: float, z) -> Measurement:
    return Measurement(gi, t, tuple(float(x) for x in z), 8.0)


def test_flies_towards_the_detected_gate() -> None:
    p = _pipeline()
    drone = np.array([0.0, 0.0, -2.5])
    gate = np.array([8.0, 1.0, -2.5])
    out = p.tick(0.0, drone, np.zeros(3), [_meas(0, -0.03, gate)])
    assert out.target == 0 and not out.hold
    v = np.array(out.velocity_m_s)
    assert np.linalg.norm(v) == pytest.approx(3.0)
    direction = (gate - drone) / np.linalg.norm(gate - drone)
    assert v / 3.0 == pytest.approx(direction, abs=1e-6)
    assert out.codes == ["init"]


def test_fast_relative_matches_the_tracker_api() -> None:
    p = _pipeline()
    t = 0.0
    for k in range(20):
        t = 0.05 * k
        z = (8.0, 0.5 * math.sin(t), -2.5 + 0.1 * t)
        p.tick(t, np.array([0.1 * k, 0.0, -2.5]), np.array([1.0, 0.2, 0.0]),
               [_meas(0, t - 0.01, z), _meas(1, t - 0.01, (16.0, 0.0, -2.4))])
    drone, vel = np.array([2.0, 0.1, -2.4]), np.array([1.0, 0.2, -0.1])
    fast_pos, fast_vel, _ = p._relative(drone, vel)
    rp, rv = p.tracker.relative_prediction(np.tile(drone, (2, 1)), np.tile(vel, (2, 1)), 3.0)
    np.testing.assert_allclose(fast_pos, rp[0], atol=1e-12)
    np.testing.assert_allclose(fast_vel, rv[0], atol=1e-12)


def test_target_switches_when_the_drone_crosses_the_gate_plane() -> None:
    p = _pipeline()
    gates = [np.array([8.0, 0.0, -2.5]), np.array([16.0, 0.0, -2.5])]
    out = p.tick(0.0, np.array([7.0, 2.0, -2.5]), np.zeros(3),
                 [_meas(0, 0.0, gates[0]), _meas(1, 0.0, gates[1])])
    assert out.target == 0 and out.passed == []
    out = p.tick(0.05, np.array([8.01, 2.0, -2.5]), np.zeros(3),
                 [_meas(0, 0.05, gates[0]), _meas(1, 0.05, gates[1])])
    assert out.passed == [0] and out.target == 1
    out = p.tick(0.1, np.array([16.5, 2.0, -2.5]), np.zeros(3), [_meas(1, 0.1, gates[1])])
    assert out.passed == [1] and out.done and out.velocity_m_s == (0.0, 0.0, 0.0)


def test_target_switches_within_reach_radius_of_the_estimate() -> None:
    p = _pipeline()
    gate = np.array([8.0, 0.0, -2.5])
    p.tick(0.0, np.array([6.0, 0.0, -2.5]), np.zeros(3), [_meas(0, 0.0, gate)])
    out = p.tick(0.05, gate - np.array([0.3, 0.0, 0.0]), np.zeros(3), [_meas(0, 0.05, gate)])
    assert out.passed == [0] and out.target == 1


def test_unseen_target_uses_the_nominal_centre_and_ages() -> None:
    p = _pipeline()
    out = p.tick(1.0, np.array([0.0, 0.0, -2.5]), np.zeros(3), [])
    assert out.detection_age_s == 0.0
    want = nominal_centre(COURSE, 0) - np.array([0.0, 0.0, -2.5])
    v = np.array(out.velocity_m_s)
    assert v / np.linalg.norm(v) == pytest.approx(want / np.linalg.norm(want))
    out = p.tick(3.0, np.array([0.0, 0.0, -2.5]), np.zeros(3), [])
    assert out.hold and out.reason == "detection_lost"


def test_nan_policy_gives_zero_then_hold() -> None:
    p = _pipeline(NanPolicy())
    gate = (8.0, 0.0, -2.5)
    holds = []
    for k in range(3):
        out = p.tick(0.05 * k, np.array([0.0, 0.0, -2.5]), np.zeros(3), [_meas(0, 0.05 * k, gate)])
        assert out.velocity_m_s == (0.0, 0.0, 0.0)
        holds.append(out.hold)
    assert holds == [False, False, True]


def test_begin_flight_resets_the_nonfinite_streak() -> None:
    p = _pipeline(NanPolicy())
    for k in range(2):
        p.tick(0.05 * k, np.array([0.0, 0.0, -2.5]), np.zeros(3),
               [_meas(0, 0.05 * k, (8, 0, -2.5))])
    p.begin_flight()
    out = p.tick(0.1, np.array([0.0, 0.0, -2.5]), np.zeros(3), [_meas(0, 0.1, (8, 0, -2.5))])
    assert not out.hold


def test_bad_gate_index_is_counted_not_fused() -> None:
    p = _pipeline()
    out = p.tick(0.0, np.array([0.0, 0.0, -2.5]), np.zeros(3), [_meas(7, 0.0, (8, 0, -2.5))])
    assert out.codes == ["bad_index"] and not p.has_track(0)


def test_pose_history_interpolates_and_clamps() -> None:
    h = PoseHistory(maxlen=4)
    assert h.at(0.0) is None
    h.add(1.0, np.array([0.0, 0, 0]), np.zeros(3), 0.0)
    h.add(2.0, np.array([2.0, 0, 0]), np.ones(3), math.pi - 0.1)
    pos, vel, yaw = h.at(1.5)
    assert pos[0] == pytest.approx(1.0) and vel[0] == pytest.approx(0.5)
    assert h.at(0.0)[0][0] == 0.0 and h.at(9.0)[0][0] == 2.0
    h.add(3.0, np.array([4.0, 0, 0]), np.zeros(3), -math.pi + 0.1)  # across the +-pi seam
    _, _, yaw = h.at(2.5)
    assert abs(math.remainder(yaw - math.pi, 2 * math.pi)) < 1e-9
    h.add(2.5, np.array([9.0, 0, 0]), np.zeros(3), 0.0)  # out of order: ignored
    assert h.latest()[0] == 3.0
    for t in (4.0, 5.0, 6.0):
        h.add(t, np.zeros(3), np.zeros(3), 0.0)
    assert len(h) == 4

"""Contract v2's pipeline: the gate-frame observation at heading 90 (hand-computed), the yaw rule's
rate limit, passing along the normal, the pendulum EKF in the gate's frame."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard import contract_v2, gateframe
from onboard.course import parse_course
from onboard.estimation import PendulumEKF, TrackerConfig
from onboard.params import VelocityLimits
from onboard.pipeline import Measurement
from onboard.pipeline_v2 import (
    GateFrameTracker,
    PipelineV2,
    action_to_velocity_scalar,
    observation_scalar,
    yaw_setpoint_scalar,
)
from onboard.safety import Safety, SafetyConfig

MARKERS = {"dictionary": "DICT_4X4_50", "size_m": 0.5,
           "centres_m": [[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]}


def _course(gate0: dict | None = None):
    """Two gates: gate 0 at (0, 8, -2.5) facing east (heading 90), gate 1 at (6, 14, -2.5)
    facing north. ``gate0`` replaces gate 0's pose fields."""
    g0 = {"order": 1, "opening_m": 1.5, "centre_m": [0.0, 8.0, -2.5], "heading_deg": 90.0,
          "markers": {**MARKERS, "ids": [0, 1, 2, 3]}}
    if gate0 is not None:
        g0 = {"order": 1, "opening_m": 1.5, "markers": {**MARKERS, "ids": [0, 1, 2, 3]}, **gate0}
    return parse_course({
        "course": {"schema": 2, "name": "east-then-north", "reach_radius_m": 0.4},
        "gates": [g0, {"order": 2, "opening_m": 1.5, "centre_m": [6.0, 14.0, -2.5],
                       "heading_deg": 0.0, "markers": {**MARKERS, "ids": [4, 5, 6, 7]}}],
        "world": {"min_m": [-6.0, -4.0, -6.0], "max_m": [12.0, 20.0, 0.0]},
        "start": {"fixed_m": [0.0, 0.0, -2.5],
                  "random": {"min_m": [-1.0, -1.0, -3.0], "max_m": [1.0, 1.0, -2.0]}},
    })


class Pursuit:
    """action = obs[0:3] (what the v2 pursuit ONNX model does), without onnxruntime."""

    def act(self, obs: np.ndarray) -> np.ndarray:
        return obs[:3].copy()


def _pipeline(course=None, **kw) -> PipelineV2:
    course = course or _course()
    lim = VelocityLimits(5.0, 3.0, 1.5, 3.0)
    return PipelineV2(course, Pursuit(), Safety(SafetyConfig.from_box(course.world, lim, 3.0)),
                      **kw)


def _meas(gi: int, t: float, z) -> Measurement:
    return Measurement(gi, t, tuple(float(x) for x in z), 6.0)


def test_observation_at_heading_90_is_the_hand_computed_one() -> None:
    p = _pipeline()
    drone, vel = np.array([1.0, 2.0, -2.0]), np.array([0.5, 1.0, 0.0])
    out = p.tick(0.0, drone, vel, [_meas(0, 0.0, (0.2, 8.0, -2.5))])
    # rel = (-0.8, 6, -0.5) in NED; the gate's axes: x east, y south (the flyer's right), z down.
    want = [6.0 / 20, 0.8 / 20, -0.5 / 20,  # R^T rel / POS_SCALE_M
            -1.0 / 5, 0.5 / 5, 0.0,  # R^T (0 - vel) / VEL_SCALE_M_S: a static gate
            6.0 / 20, -6.0 / 20, 0.0,  # the next gate's offset (6, 6, 0) in gate 0's axes
            0.0, -1.0, 0.0,  # the next gate's normal, north, in gate 0's axes
            0.0]  # not the last gate
    np.testing.assert_allclose(out.obs, want, atol=1e-6)
    # Pursuit flies at the centre: the gate-frame action rotated back is the NED direction.
    rel = np.array([-0.8, 6.0, -0.5])
    np.testing.assert_allclose(out.velocity_m_s, 3.0 * rel / np.linalg.norm(rel), atol=1e-5)
    assert out.target == 0 and not out.hold


def test_last_gate_zeroes_the_next_gate_fields() -> None:
    p = _pipeline()
    p.target = 1
    out = p.tick(0.0, np.array([6.0, 10.0, -2.5]), np.zeros(3), [])
    # Gate 1 faces north: its frame is the world's; the never-seen target is the nominal centre.
    np.testing.assert_allclose(out.obs, [0.0, 4.0 / 20, 0.0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1.0],
                               atol=1e-7)


def test_scalar_observation_is_bit_identical_to_the_batch() -> None:
    rng = np.random.default_rng(3)
    n = 400
    R = contract_v2.gate_rotation(rng.uniform(-np.pi, np.pi, n), rng.uniform(-0.9, 0.9, n))
    rel_pos, rel_vel = rng.normal(0, 15, (n, 3)), rng.normal(0, 4, (n, 3))
    nxt, nrm = rng.normal(0, 10, (n, 3)), rng.normal(0, 1, (n, 3))
    last = rng.random(n) < 0.3
    batch = contract_v2.observation_batch(R, rel_pos, rel_vel, nxt, nrm, last)
    rows = [tuple(tuple(r) for r in Ri.tolist()) for Ri in R]
    for i in range(n):
        got = observation_scalar(rows[i], rel_pos[i].tolist(), rel_vel[i].tolist(),
                                 nxt[i].tolist(), nrm[i].tolist(), bool(last[i]))
        assert got is not None and got.dtype == np.float32
        assert got.tobytes() == batch[i].tobytes(), i
    bad = observation_scalar(rows[0], [math.nan, 0.0, 0.0], [0.0] * 3, [0.0] * 3, [1.0, 0, 0], True)
    assert bad is None


def test_yaw_turns_at_the_rate_limit_towards_the_target() -> None:
    p = _pipeline()
    drone = np.array([1.0, 2.0, -2.0])
    bearing_deg = math.degrees(math.atan2(6.0, -0.8))  # ~97.6: the target is east, a bit behind
    meas = [_meas(0, 0.0, (0.2, 8.0, -2.5))]
    # Before the flight nothing is commanded: each tick steps from the measured yaw.
    for k in range(3):
        out = p.tick(0.05 * k, drone, np.zeros(3), meas, drone_yaw_rad=math.radians(10.0))
        assert out.yaw_deg == pytest.approx(10.0 + 4.5)  # 90 deg/s * 50 ms
    p.begin_flight()
    assert p.set_yaw_rate_limit(45.0) == pytest.approx(math.radians(45.0))
    yaws = [p.tick(0.2 + 0.05 * k, drone, np.zeros(3), meas, drone_yaw_rad=0.0).yaw_deg
            for k in range(60)]
    steps = np.diff([0.0, *yaws])
    assert np.all(steps <= 2.25 + 1e-9)  # 45 deg/s: the vehicle's limit is the lower
    assert steps[0] == pytest.approx(2.25)
    assert yaws[-1] == pytest.approx(bearing_deg, abs=1e-9)  # reached, then held
    # A limit above the contract's is capped at the contract's.
    assert p.set_yaw_rate_limit(400.0) == pytest.approx(contract_v2.YAW_RATE_MAX_RAD_S)
    assert p.set_yaw_rate_limit(None) == pytest.approx(contract_v2.YAW_RATE_MAX_RAD_S)


def test_yaw_near_the_gate_turns_to_its_heading_and_a_hold_keeps_it() -> None:
    p = _pipeline()
    p.begin_flight()
    near = np.array([0.3, 7.5, -2.5])  # 0.58 m from the centre: face the gate's heading, 90
    ys = [p.tick(0.05 * k, near, np.zeros(3), [], drone_yaw_rad=math.radians(80.0)).yaw_deg
          for k in range(5)]
    assert ys == pytest.approx([84.5, 89.0, 90.0, 90.0, 90.0])
    # After the last gate the yaw stays where it was.
    p.target = p.n_gates
    assert p.tick(1.0, near, np.zeros(3), []).yaw_deg == pytest.approx(90.0)


def test_passing_is_along_the_normal_not_the_x_plane() -> None:
    p = _pipeline()
    # In front of gate 0 (which faces east) but past its x: v1's rule would call it passed.
    p.tick(0.0, np.array([0.5, 2.0, -2.5]), np.zeros(3), [])
    out = p.tick(0.05, np.array([0.6, 2.1, -2.5]), np.zeros(3), [])
    assert out.target == 0 and out.passed == [] and out.crossings == []
    # Through its plane (y = 8) at the centre: passed.
    p.tick(0.10, np.array([0.05, 7.9, -2.5]), np.zeros(3), [])
    out = p.tick(0.15, np.array([0.05, 8.1, -2.45]), np.zeros(3), [])
    assert out.passed == [0] and out.target == 1
    assert out.crossings[0][:2] == [0, "passed"] and out.crossings[0][2] < 0.1


def test_an_off_centre_crossing_moves_the_target_on_and_is_logged() -> None:
    p = _pipeline()
    p.tick(0.0, np.array([1.5, 7.8, -2.5]), np.zeros(3), [])
    out = p.tick(0.05, np.array([1.5, 8.2, -2.5]), np.zeros(3), [])
    assert out.passed == [0] and out.target == 1
    assert out.crossings[0][:2] == [0, "off_centre"]
    assert out.crossings[0][2] == pytest.approx(1.5, abs=1e-9)


def test_backwards_through_the_plane_is_no_pass() -> None:
    p = _pipeline()
    p.tick(0.0, np.array([0.0, 8.3, -2.5]), np.zeros(3), [])  # behind gate 0 (east of it)...
    out = p.tick(0.05, np.array([0.0, 7.0, -2.5]), np.zeros(3), [])  # ...flying west through it
    assert out.passed == [] and out.target == 0


def _swing(pivot, heading_rad, rod_m, amp_rad, omega, t):
    th = amp_rad * math.sin(omega * t)
    return gateframe.swing_centre_m(np.array(pivot), heading_rad, 0.0, rod_m, th)


def test_pendulum_ekf_in_the_gate_frame_tracks_a_gate_swinging_at_heading_90() -> None:
    course = _course({"pivot_m": [0.0, 8.0, 0.0], "heading_deg": 90.0, "rod_length_m": [2.5, 2.5],
                      "amplitude_rad": [0.3, 0.3], "phase_rad": [0.0, 0.0],
                      "omega_rad_s": [0.7, 0.7]})
    p = _pipeline(course, tracker_kind="pendulum_ekf")
    tr = p.trackers[0]
    assert isinstance(tr, GateFrameTracker) and isinstance(tr.inner, PendulumEKF)
    assert tuple(tr.inner.pivot_m) == (0.0, 0.0, 0.0)
    R = contract_v2.gate_rotation(math.pi / 2)
    ref = PendulumEKF((0.0, 0.0, 0.0), p.tracker_cfg)  # what the wrapper must run inside
    drone = np.array([0.0, 1.0, -2.5])
    for k in range(80):
        t = 0.05 * k
        z = _swing((0.0, 8.0, 0.0), math.pi / 2, 2.5, 0.3, 0.7, t)
        assert abs(z[1] - 8.0) < 1e-12  # it swings in its own plane, y = 8 (north-south)
        p.tick(t, drone, np.zeros(3), [Measurement(0, t, tuple(z.tolist()), 7.0)])
        if k:
            ref.predict(0.05)
        ref.update(R.T @ (z - np.array([0.0, 8.0, 0.0])), 7.0)
    np.testing.assert_allclose(tr.inner.x, ref.x, rtol=0, atol=1e-12)
    true_now = _swing((0.0, 8.0, 0.0), math.pi / 2, 2.5, 0.3, 0.7, 0.05 * 79)
    np.testing.assert_allclose(tr.position_m, true_now, atol=0.02)
    np.testing.assert_allclose(tr.position_m, R @ ref.position_m + [0.0, 8.0, 0.0], atol=1e-12)
    rp, rv = tr.relative_prediction(drone, np.zeros(3), 3.0)
    rp_g, rv_g = ref.relative_prediction(R.T @ (drone - [0.0, 8.0, 0.0]), np.zeros(3), 3.0)
    np.testing.assert_allclose(rp, R @ rp_g, atol=1e-12)
    np.testing.assert_allclose(rv, R @ rv_g, atol=1e-12)
    # A static gate keeps the CV filter whatever the policy's kind.
    assert not isinstance(p.trackers[1], GateFrameTracker)


def test_gate_frame_tracker_at_heading_0_is_the_world_ekf() -> None:
    cfg = TrackerConfig(dims=3)
    pivot = np.array([8.0, 0.3, 0.0])
    world = PendulumEKF(pivot, cfg)
    wrapped = GateFrameTracker(PendulumEKF((0.0, 0.0, 0.0), cfg),
                               tuple(tuple(r) for r in np.eye(3).tolist()), tuple(pivot))
    for k in range(40):
        t = 0.05 * k
        z = _swing(pivot, 0.0, 2.2, 0.4, 0.8, t)
        codes = []
        for tr in (world, wrapped):
            if k:
                tr.predict(0.05)
            codes.append(tr.update(z, 5.0))
        assert codes[0] == codes[1]
    np.testing.assert_allclose(wrapped.position_m, world.position_m, atol=1e-12)
    a = wrapped.relative_prediction([1.0, 0.0, -2.5], [2.0, 0.1, 0.0], 3.0)
    b = world.relative_prediction([1.0, 0.0, -2.5], [2.0, 0.1, 0.0], 3.0)
    np.testing.assert_allclose(a[0], b[0], atol=1e-12)
    np.testing.assert_allclose(a[1], b[1], atol=1e-12)
    assert wrapped.copy().position_m.tolist() == wrapped.position_m.tolist()


def test_warm_changes_nothing() -> None:
    p = _pipeline()
    p.begin_flight()
    meas = [_meas(0, 0.0, (0.2, 8.0, -2.5))]
    p.tick(0.0, np.array([1.0, 2.0, -2.0]), np.zeros(3), meas, drone_yaw_rad=0.3)
    before = (p.target, p._yaw_sp_rad, p._prev_pos, p.trackers[0].position_m.tolist())
    p.warm(0.05)
    assert (p.target, p._yaw_sp_rad, p._prev_pos, p.trackers[0].position_m.tolist()) == before


def test_a_target_seen_long_ago_gets_its_age_from_the_switch() -> None:
    p = _pipeline()
    p.begin_flight()
    # Gate 1 seen once at the start, then never again (the camera turned away).
    p.tick(0.0, np.array([0.0, 2.0, -2.5]), np.zeros(3), [_meas(1, 0.0, (6.0, 14.0, -2.5))])
    for k in range(1, 60):
        out = p.tick(0.05 * k, np.array([0.0, 2.0 + 0.1 * k, -2.5]), np.zeros(3),
                     [_meas(0, 0.05 * k, (0.0, 8.0, -2.5))])
        if out.target == 1:
            break
    assert out.target == 1 and out.passed == [0]
    t_switch = 0.05 * k
    assert p.trackers[1].time_since_update_s > 1.1  # older than coast + lost: v1 would hold
    assert not out.hold and out.detection_age_s == pytest.approx(0.0)
    out = p.tick(t_switch + 0.3, np.array([0.3, 8.3, -2.5]), np.zeros(3), [])
    assert not out.hold and out.detection_age_s == pytest.approx(0.3)
    out = p.tick(t_switch + 1.2, np.array([0.5, 8.5, -2.5]), np.zeros(3), [])
    assert out.hold and out.reason == "detection_lost"  # the limits still hold after the switch


def test_scalar_action_and_yaw_are_bit_identical_to_the_batch() -> None:
    rng = np.random.default_rng(8)
    for _ in range(2000):
        R = contract_v2.gate_rotation(rng.uniform(-4, 4), rng.uniform(-1, 1))
        a = rng.normal(0, 0.8, 3)
        a[rng.integers(3)] = 0.0 if rng.random() < 0.3 else a[0]
        if rng.random() < 0.05:
            a[:] = 0.0  # stop
        want = contract_v2.action_to_velocity_batch(R[None], a[None], 3.0)[0]
        got = np.array(action_to_velocity_scalar(tuple(map(tuple, R.tolist())), a.tolist(), 3.0))
        assert got.tobytes() == want.tobytes()
        now, heading, rate = rng.uniform(-4, 4), rng.uniform(-4, 4), rng.uniform(0.1, 3.0)
        rel = rng.normal(0, 2, 3)
        want_yaw = contract_v2.yaw_setpoint_rad(now, rel[None], heading, 0.05, rate)[0]
        assert np.float64(yaw_setpoint_scalar(now, rel.tolist(), heading, 0.05, rate)).tobytes() \
            == want_yaw.tobytes()

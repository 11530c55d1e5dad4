from __future__ import annotations

import numpy as np
import pytest

from onboard.course import load_course
from sitl import world as w

# Real PX4 SIH, offboard velocity steps (shared/notes/MAVSDK4_AND_PX4_FACTS.md)
T_S = np.array([0.2, 0.4, 0.6, 0.8, 1.0, 1.4, 2.0, 3.0, 3.8])
NORTH_2 = np.array([0.07, 0.45, 0.88, 1.18, 1.33, 1.45, 1.51, 1.58, 1.63])
EAST_3 = np.array([0.14, 0.73, 1.31, 1.73, 1.97, 2.17, 2.28, 2.37, 2.44])


@pytest.mark.parametrize("dt_s", [0.01, 0.05])
def test_default_response_matches_px4_sih_within_15_percent(dt_s: float) -> None:
    north = w.step_response(0, 2.0, T_S, dt_s).vel_m_s
    east = w.step_response(1, 3.0, T_S, dt_s).vel_m_s
    assert np.all(np.abs(north - NORTH_2) <= 0.15 * NORTH_2)
    assert np.all(np.abs(east - EAST_3) <= 0.15 * EAST_3)


def test_gate_motion_is_the_inverted_pendulum_and_velocity_is_its_derivative() -> None:
    course = load_course()
    g = w.sample_gates(course, np.random.default_rng(3), n=4, dynamic=True)
    t = np.array([0.0, 1.0, 2.5, 7.0])
    c = g.centres_m(t)
    th = g.angle_rad(t)
    np.testing.assert_allclose(c[..., 1] - g.pivot_m[..., 1], g.rod_length_m * np.sin(th))
    np.testing.assert_allclose(c[..., 2] - g.pivot_m[..., 2], -g.rod_length_m * np.cos(th))
    assert np.all(c[..., 2] < 0)  # above the ground (z down)
    h = 1e-6
    numeric = (g.centres_m(t + h) - g.centres_m(t - h)) / (2 * h)
    np.testing.assert_allclose(g.velocities_m_s(t), numeric, atol=1e-6)
    lo, hi = course.gates[0].omega_rad_s
    assert np.all((g.omega_rad_s >= lo) & (g.omega_rad_s <= hi))


def test_static_gates_do_not_move() -> None:
    g = w.sample_gates(load_course(), np.random.default_rng(0), n=2, dynamic=False)
    np.testing.assert_array_equal(g.centres_m(0.0), g.centres_m(5.0))
    np.testing.assert_array_equal(g.velocities_m_s(3.0), 0.0)


def test_starts_fixed_and_random_inside_region() -> None:
    course = load_course()
    fixed = w.sample_starts(course, np.random.default_rng(0), 3, random=False)
    np.testing.assert_array_equal(fixed, np.tile(course.start.fixed_m, (3, 1)))
    rnd = w.sample_starts(course, np.random.default_rng(0), 500, random=True)
    assert np.all(rnd >= course.start.random.min_m) and np.all(rnd <= course.start.random.max_m)


def test_kinematic_is_the_thesis_constant_speed() -> None:
    v = w.VehicleBatch(2, 0.05, "kinematic")
    v.reset(np.ones(2, dtype=bool), np.zeros((2, 3)))
    cmd = np.array([[3.0, 0, 0], [0, -3.0, 0]])
    for _ in range(20):
        v.step(cmd)
    np.testing.assert_allclose(v.pos_m, [[3.0, 0, 0], [0, -3.0, 0]])


def test_limits_clamp_commands_and_acceleration() -> None:
    p = w.VehicleParams().with_limits_from_params({"MPC_XY_VEL_MAX": 2.0, "MPC_ACC_HOR": 1.0})
    v = w.VehicleBatch(1, 0.01, "px4", p)
    v.reset(np.ones(1, dtype=bool), np.zeros((1, 3)))
    vel = []
    for _ in range(500):
        v.step(np.array([[10.0, 0, 10.0]]))
        vel.append(v.vel_m_s[0].copy())
    vel = np.array(vel)
    assert vel[:, 0].max() <= 2.0 + 1e-9
    assert np.abs(np.diff(vel[:, 0])).max() <= 1.0 * 0.01 + 1e-9
    assert vel[:, 2].max() <= 1.5 + 1e-9  # MPC_Z_VEL_MAX_DN


def test_randomisation_varies_the_response_but_keeps_gain_below_one() -> None:
    v = w.VehicleBatch(64, 0.05, "px4", randomisation=w.Randomisation())
    v.reset(np.ones(64, dtype=bool), np.zeros((64, 3)), rng=np.random.default_rng(1))
    for _ in range(200):
        v.step(np.tile([2.0, 0.0, 0.0], (64, 1)))
    final = v.vel_m_s[:, 0]
    assert final.std() > 0.01
    assert np.all(final <= 2.0)


def test_reset_at_velocity_holds_it() -> None:
    v = w.VehicleBatch(1, 0.05, "px4")
    v.reset(np.ones(1, dtype=bool), np.zeros((1, 3)), vel_m_s=np.array([[1.0, 0.5, 0.0]]))
    gsum = v._g_fast + v._g_slow
    cmd = np.array([[1.0, 0.5, 0.0]]) / gsum
    cmd[np.isnan(cmd)] = 0
    for _ in range(40):
        v.step(cmd)
    np.testing.assert_allclose(v.vel_m_s, [[1.0, 0.5, 0.0]], atol=1e-9)

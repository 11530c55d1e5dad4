"""onboard.gateframe against hand-computed cases, and against v1's geometry at heading 0."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard import gateframe as gf
from onboard.course import load_bundled_course, load_course
from sitl.camera import gate_rotation
from sitl.world import sample_gates

S30, C30 = 0.5, math.sqrt(3) / 2
R2 = math.sqrt(0.5)


def test_rotation_columns_are_the_gate_axes() -> None:
    assert np.array_equal(gf.rotation(0.0), np.eye(3))
    # Facing east: forward east, right south, down down.
    np.testing.assert_allclose(gf.rotation(math.pi / 2), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    # Tilted up 30 deg while facing north: forward climbs, right stays east, the face leans back.
    np.testing.assert_allclose(gf.rotation(0.0, math.radians(30)),
                               [[C30, 0, S30], [0, 1, 0], [-S30, 0, C30]], atol=1e-15)
    np.testing.assert_allclose(gf.normal(math.pi / 4, math.radians(30)), [C30 * R2, C30 * R2, -S30],
                               atol=1e-15)
    R = gf.rotation(np.array([0.3, -2.0]), np.array([0.2, 0.9]), np.array([0.5, -0.4]))
    assert R.shape == (2, 3, 3)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), (2, 3, 3)), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(R), [1.0, 1.0], atol=1e-14)
    # The y axis stays horizontal whatever the tilt (swing 0).
    assert np.all(np.abs(gf.rotation(np.linspace(-3, 3, 7), np.linspace(-1, 1, 7))[:, 2, 1]) < 1e-15)


def test_swing_is_v1s_rx_at_heading_zero() -> None:
    for theta in (-0.45, 0.0, 0.3):
        np.testing.assert_array_equal(gf.rotation(0.0, 0.0, theta), gate_rotation(theta))


def test_world_gate_transforms_hand_cases() -> None:
    origin = np.array([10.0, 5.0, -2.0])
    R = gf.rotation(math.pi / 2)  # facing east
    pts = np.array([[10.0, 8.0, -2.0], [9.0, 5.0, -2.0], [10.0, 5.0, -3.0]])
    # 3 m east is 3 m ahead; 1 m south is 1 m to the right; 1 m up is 1 m up.
    np.testing.assert_allclose(gf.to_gate(pts, origin, R), [[3, 0, 0], [0, 1, 0], [0, 0, -1]], atol=1e-15)
    np.testing.assert_allclose(gf.to_world(gf.to_gate(pts, origin, R), origin, R), pts, atol=1e-14)
    # A velocity north-east in the frame of a gate facing north-east and tilted up 30 deg.
    v = gf.vector_to_gate(np.array([R2, R2, 0.0]), gf.rotation(math.pi / 4, math.radians(30)))
    np.testing.assert_allclose(v, [C30, 0.0, S30], atol=1e-15)


def test_relative_pose_of_the_next_gate() -> None:
    # Target facing north at (8, 0, -2.5); next gate 8 m on, facing north-east at (16, 2, -2.5):
    # 8 m ahead, 2 m right, turned 45 deg to the right.
    pos, R_ab = gf.relative_pose(np.array([8.0, 0.0, -2.5]), gf.rotation(0.0),
                                 np.array([16.0, 2.0, -2.5]), gf.rotation(math.pi / 4))
    np.testing.assert_allclose(pos, [8.0, 2.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(R_ab, gf.rotation(math.pi / 4), atol=1e-15)
    # Seen from a gate facing east at the origin, a gate 3 m north facing north is 3 m to its
    # left and turned 90 deg to the left.
    pos, R_ab = gf.relative_pose(np.zeros(3), gf.rotation(math.pi / 2), np.array([3.0, 0.0, 0.0]),
                                 gf.rotation(0.0))
    np.testing.assert_allclose(pos, [0.0, -3.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(R_ab, gf.rotation(-math.pi / 2), atol=1e-15)


def test_swing_centre_in_the_gates_own_plane() -> None:
    # Facing east, pivot at the origin, L = 2 m, swung +30 deg: the rod leans to the gate's right
    # (south), c = 2 (sin 30 * right - cos 30 * down) = (-1, 0, -sqrt 3).
    c = gf.swing_centre_m(np.zeros(3), math.pi / 2, 0.0, 2.0, math.radians(30))
    np.testing.assert_allclose(c, [-1.0, 0.0, -math.sqrt(3)], atol=1e-15)
    # Tilted 30 deg up, facing north, not swung: the rod lies along the leaning face.
    c = gf.swing_centre_m(np.zeros(3), 0.0, math.radians(30), 2.0, 0.0)
    np.testing.assert_allclose(c, [-2 * S30, 0.0, -2 * C30], atol=1e-15)
    # The swing never leaves the plane: centre minus pivot is normal to the gate's normal.
    theta = np.linspace(-0.5, 0.5, 11)
    c = gf.swing_centre_m(np.array([3.0, -1.0, 0.0]), 1.1, 0.4, 2.5, theta)
    assert np.all(np.abs((c - [3.0, -1.0, 0.0]) @ gf.normal(1.1, 0.4)) < 1e-14)


def test_centres_and_velocities_equal_v1s_at_heading_zero() -> None:
    course = load_course()
    gm = sample_gates(course, np.random.default_rng(3), n=5)
    t = np.array([0.0, 0.7, 2.1, 5.0, 9.3])[:, None]
    theta = gf.swing_angle_rad(gm.amplitude_rad, gm.omega_rad_s, gm.phase_rad, t)
    np.testing.assert_array_equal(theta, gm.angle_rad(t[:, 0]))
    np.testing.assert_array_equal(gf.swing_centre_m(gm.pivot_m, 0.0, 0.0, gm.rod_length_m, theta),
                                  gm.centres_m(t[:, 0]))
    v = gf.swing_velocity_m_s(0.0, 0.0, gm.rod_length_m, gm.amplitude_rad, gm.omega_rad_s, gm.phase_rad, t)
    np.testing.assert_allclose(v, gm.velocities_m_s(t[:, 0]), atol=1e-15)


def test_swing_velocity_is_the_derivative_of_the_centre() -> None:
    args = dict(heading_rad=2.0, tilt_rad=-0.3, rod_length_m=2.5)
    amp, om, ph, t, dt = 0.4, 0.8, 1.0, 3.0, 1e-6

    def centre(ts: float) -> np.ndarray:
        return gf.swing_centre_m(np.zeros(3), swing_rad=gf.swing_angle_rad(amp, om, ph, ts), **args)

    fd = (centre(t + dt) - centre(t - dt)) / (2 * dt)
    np.testing.assert_allclose(gf.swing_velocity_m_s(amplitude_rad=amp, omega_rad_s=om, phase_rad=ph,
                                                     t_s=t, **args), fd, atol=1e-8)


def test_marker_corners_hand_case() -> None:
    corners = gf.marker_corners_gate(np.array([[1.0, -1.0]]), 0.5)
    # TL, TR, BR, BL as seen flying through (right = +y, down = +z).
    np.testing.assert_array_equal(corners[0], [[0, 0.75, -1.25], [0, 1.25, -1.25], [0, 1.25, -0.75],
                                               [0, 0.75, -0.75]])
    # Gate facing east at (10, 0, -2.5): right is south (-x), so y = 0.75 is x = 9.25.
    world = gf.marker_corners_world(np.array([10.0, 0.0, -2.5]), gf.rotation(math.pi / 2), corners)
    np.testing.assert_allclose(world[0, 0], [9.25, 0.0, -3.75], atol=1e-15)
    # Batched over two gates: shape (2, M, 4, 3); the heading-0 one is just a shift.
    both = gf.marker_corners_world(np.array([[8.0, 0.0, -2.5], [10.0, 0.0, -2.5]]),
                                   gf.rotation(np.array([0.0, math.pi / 2])), corners)
    assert both.shape == (2, 1, 4, 3)
    np.testing.assert_array_equal(both[0], corners + np.array([8.0, 0.0, -2.5]))
    np.testing.assert_allclose(both[1], world, atol=1e-15)


def _tilted_gate() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A gate at (10, 0, -3) facing north, tilted up 30 deg: normal (cos 30, 0, -sin 30), face
    'down' (sin 30, 0, cos 30)."""
    R = gf.rotation(0.0, math.radians(30))
    return np.array([10.0, 0.0, -3.0]), R, R[:, 0]


def test_pass_along_a_tilted_normal() -> None:
    c, R, n = _tilted_gate()
    down = R[:, 2]
    # Along the normal through a point 0.3 m down the face: a pass, crossed half way, 0.3 m off.
    x = gf.crossing(c + 0.3 * down - n, c + 0.3 * down + n, c, c, R, 0.4)
    assert int(x.outcome) == gf.PASSED
    assert float(x.frac) == pytest.approx(0.5, abs=1e-12)
    np.testing.assert_allclose(x.offset_m, [0.0, 0.0, 0.3], atol=1e-12)
    assert float(x.miss_m) == pytest.approx(0.3, abs=1e-12)
    # Horizontally through the centre also crosses the plane at the centre: a pass.
    x = gf.crossing(np.array([9.0, 0.0, -3.0]), np.array([11.0, 0.0, -3.0]), c, c, R, 0.4)
    assert int(x.outcome) == gf.PASSED and float(x.miss_m) == pytest.approx(0.0, abs=1e-12)


def test_off_centre_crossing_of_a_tilted_gate_is_a_collision() -> None:
    c, R, n = _tilted_gate()
    # Along the normal, 0.6 m right of the centre: crossed, off centre.
    right = R[:, 1]
    x = gf.crossing(c + 0.6 * right - n, c + 0.6 * right + n, c, c, R, 0.4)
    assert int(x.outcome) == gf.OFF_CENTRE
    assert float(x.miss_m) == pytest.approx(0.6, abs=1e-12)
    # Horizontally 1 m above the centre (z = -4): the face leans back towards the drone, so its
    # plane is met at x = 10 - tan 30 (not at x = 10 as a v1 plane would be), at
    # (10 - 0.5774, 0, -4): 1 / cos 30 = 1.1547 m up the face from the centre.
    p0, p1 = np.array([9.0, 0.0, -4.0]), np.array([11.0, 0.0, -4.0])
    x = gf.crossing(p0, p1, c, c, R, 0.4)
    assert int(x.outcome) == gf.OFF_CENTRE
    assert float(x.frac) == pytest.approx((1.0 - math.tan(math.radians(30))) / 2, abs=1e-12)
    assert float(x.miss_m) == pytest.approx(1 / C30, abs=1e-12)
    np.testing.assert_allclose(x.offset_m, [0.0, 0.0, -1 / C30], atol=1e-12)


def test_no_crossing_backward_and_batched() -> None:
    c, R, n = _tilted_gate()
    cases = [
        (c - 2 * n, c - n, gf.NO_CROSSING),  # still in front
        (c + n, c + 2 * n, gf.NO_CROSSING),  # already through
        (c + n, c - n, gf.BACKWARD),  # through the back
        (c - n, c, gf.PASSED),  # ends on the plane: counted on this step
        (c - n, c + n + np.array([0.0, 3.0, 0.0]), gf.OFF_CENTRE),
    ]
    p0 = np.array([a for a, _, _ in cases])
    p1 = np.array([b for _, b, _ in cases])
    x = gf.crossing(p0, p1, c, c, R, 0.4)
    assert x.outcome.tolist() == [o for _, _, o in cases]
    assert np.isnan(x.frac[0]) and np.isnan(x.miss_m[1])
    for i, (a, b, o) in enumerate(cases):  # batched == one at a time
        one = gf.crossing(a, b, c, c, R, 0.4)
        assert int(one.outcome) == o
        np.testing.assert_array_equal(one.miss_m, x.miss_m[i])


def test_a_moving_gate_is_met_where_it_is_when_crossed() -> None:
    # Facing east (its plane is y = 0, right is south); the centre slides north in the plane
    # from x = -1 to x = +1 over the step while the drone crosses at x = 0 half way.
    R = gf.rotation(math.pi / 2)
    c0, c1 = np.array([-1.0, 0.0, -2.0]), np.array([1.0, 0.0, -2.0])
    p0, p1 = np.array([0.0, -1.0, -2.0]), np.array([0.0, 1.0, -2.0])
    x = gf.crossing(p0, p1, c0, c1, R, 0.4)
    assert int(x.outcome) == gf.PASSED and float(x.miss_m) == pytest.approx(0.0, abs=1e-12)
    # Had the gate stood still at c0 the same flight would have crossed 1 m off centre.
    assert int(gf.crossing(p0, p1, c0, c0, R, 0.4).outcome) == gf.OFF_CENTRE


def test_bundled_course_poses_through_the_gate_frame() -> None:
    """Each slalom gate's normal is its heading; a drone on the line of gates crosses each one
    at its centre (the line makes 45 deg with every normal)."""
    slalom = load_bundled_course("slalom", v2_geometry=True)
    for k, g in enumerate(slalom.gates):
        R = gf.rotation(math.radians(g.heading_deg))
        np.testing.assert_allclose(R[:, 0], [R2, math.copysign(R2, g.heading_deg), 0.0], atol=1e-15)
        c = np.array(slalom.nominal_centre_m(k))
        step = np.array([1.0, 0.0, 0.0])
        x = gf.crossing(c - step, c + step, c, c, R, slalom.reach_radius_m)
        assert int(x.outcome) == gf.PASSED and float(x.miss_m) == pytest.approx(0.0, abs=1e-12)

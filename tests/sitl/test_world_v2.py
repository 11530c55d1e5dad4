"""GateMotions at any heading and tilt (sitl/world.py, course schema v2)."""

from __future__ import annotations

import math

import numpy as np

from onboard import gateframe
from onboard.course import default_course, load_bundled_course
from sitl.world import sample_gates


def test_v1_course_is_unoriented_and_unchanged() -> None:
    gm = sample_gates(default_course(), np.random.default_rng(3), 4)
    assert not gm.oriented
    t = np.array([0.0, 0.7, 1.3, 2.9])
    th = gm.angle_rad(t)
    # v1's formula, by hand: pivot + L (0, sin θ, -cos θ).
    want = gm.pivot_m.copy()
    want[..., 1] += gm.rod_length_m * np.sin(th)
    want[..., 2] -= gm.rod_length_m * np.cos(th)
    assert np.array_equal(gm.centres_m(t), want)
    # The rotation at heading 0 is Rx(θ): the gate's y axis is (0, cos θ, sin θ).
    R = gm.rotations(t)
    assert np.allclose(R[..., :, 1], np.stack([0 * th, np.cos(th), np.sin(th)], axis=-1))


def test_oriented_gate_swings_in_its_own_plane() -> None:
    course = load_bundled_course("loop", v2_geometry=True)
    gm = sample_gates(course, np.random.default_rng(1), 2)
    assert gm.oriented
    swinging = [k for k, g in enumerate(course.gates) if g.swinging]
    assert swinging and gm.heading_rad[0, 1] == math.radians(course.gates[1].heading_deg)
    t = np.linspace(0.0, 3.0, 7)
    for ti in t:
        c = gm.centres_m(np.full(2, ti))
        v = gm.velocities_m_s(np.full(2, ti))
        n = gateframe.normal(gm.heading_rad, gm.tilt_rad)
        # The centre never leaves the plane through the pivot normal to the gate's normal, and
        # its velocity lies in that plane.
        assert np.allclose(((c - gm.pivot_m) * n).sum(-1), 0.0, atol=1e-12)
        assert np.allclose((v * n).sum(-1), 0.0, atol=1e-12)
    # Velocity is the time derivative of the centre (central difference).
    h = 1e-6
    k = swinging[0]
    num = (gm.centres_m(np.full(2, 1.0 + h)) - gm.centres_m(np.full(2, 1.0 - h))) / (2 * h)
    assert np.allclose(num[:, k], gm.velocities_m_s(np.full(2, 1.0))[:, k], atol=1e-6)


def test_static_v2_gate_stays_at_its_centre() -> None:
    course = load_bundled_course("slalom", v2_geometry=True)
    gm = sample_gates(course, np.random.default_rng(0), 1)
    c = gm.centres_m(np.array([2.5]))[0]
    assert np.allclose(c, [g.pivot_m for g in course.gates])
    assert np.allclose(gm.velocities_m_s(np.array([2.5])), 0.0)

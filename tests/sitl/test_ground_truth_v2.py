"""The mock's ground truth on v2 courses: a pass is the gate's plane crossed along its normal
within the reach radius, for every gate of an N-gate course in order; an off-centre or backward
crossing of the target gate is a collision with its miss; a tilted normal is followed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from onboard import gateframe
from onboard.course import load_bundled_course, load_course
from sitl.ground_truth import GroundTruth
from sitl.world import GateMotions, sample_gates

T0_S = 100.0
STEP_S = 0.01


def _cross(gt: GroundTruth, t_s: float, point_m: np.ndarray, direction_m: np.ndarray,
           step_m: float = 0.05) -> None:
    """Two physics steps either side of ``point_m`` at ``t_s``, moving along ``direction_m``:
    the crossing instant is ``t_s`` and the crossing point ``point_m`` (for any plane through it
    that the segment is not parallel to)."""
    d = np.asarray(direction_m, dtype=float) / np.linalg.norm(direction_m)
    # A fresh segment: forget the last sample (what a reset does, but keeping the target), so
    # the jump from the last segment crosses no plane.
    gt._prev_pos, gt._prev_t = None, None
    gt.step(t_s - STEP_S / 2, point_m - step_m * d, flying=True)
    gt.step(t_s + STEP_S / 2, point_m + step_m * d, flying=True)


def _fly_every_gate(course_name: str, seed: int) -> tuple[GroundTruth, GateMotions, list[float]]:
    course = load_bundled_course(course_name, v2_geometry=True)
    gates = sample_gates(course, np.random.default_rng(seed), 1)
    gt = GroundTruth(course, gates, T0_S)
    times = []
    for k in range(len(course.gates)):
        t = T0_S + 2.0 + 1.5 * k
        centre = gates.centres_m(t - T0_S)[0, k]
        normal = gateframe.normal(gates.heading_rad[0, k], gates.tilt_rad[0, k])
        _cross(gt, t, centre, normal)
        times.append(t)
    return gt, gates, times


@pytest.mark.parametrize(("name", "n_gates"), [("slalom", 5), ("loop", 6)])
def test_every_gate_of_an_n_gate_course_is_passed_along_its_normal(name, n_gates):
    gt, gates, times = _fly_every_gate(name, seed=4)
    passes = gt.gate_passes
    assert [p.gate_index for p in passes] == list(range(n_gates))
    for k, p in enumerate(passes):
        assert p.outcome == "passed" and p.direction == 1 and p.reached and p.inside_opening
        assert p.t_s == pytest.approx(times[k], abs=1e-9)
        assert p.miss_m < 1e-9  # through the true centre at that instant (a swinging one too)
        want = gates.centres_m(times[k] - T0_S)[0, k]
        assert p.centre_m == pytest.approx(tuple(want), abs=1e-12)
    assert gt.collisions == [] and gt.target is None
    s = gt.summary()
    assert s["next_gate"] is None
    assert [g["heading_rad"] for g in s["gates"]] == pytest.approx(list(gates.heading_rad[0]))


def test_a_gate_flown_along_the_world_x_is_judged_along_its_own_normal():
    """Slalom gate 0 faces 45 deg: flying north (45 deg off its normal) through a point 0.3 m to
    the right of its centre in its face is a forward crossing there, a pass (reach 0.4 m), with
    the offset in the gate's own axes."""
    course = load_bundled_course("slalom", v2_geometry=True)
    gates = sample_gates(course, np.random.default_rng(0), 1)
    gt = GroundTruth(course, gates, T0_S)
    c = gates.centres_m(0.0)[0, 0]
    right = gates.rotations(0.0)[0, 0][:, 1]
    assert right == pytest.approx([-math.sqrt(0.5), math.sqrt(0.5), 0.0])
    _cross(gt, T0_S + 1.0, c + 0.3 * right, np.array([1.0, 0.0, 0.0]))
    (p,) = gt.gate_passes
    assert (p.gate_index, p.outcome, p.direction) == (0, "passed", 1)
    assert p.offset_m == pytest.approx((0.0, 0.3, 0.0), abs=1e-9)
    assert p.position_m == pytest.approx(tuple(c + 0.3 * right), abs=1e-9)
    # Flying east through the same point is also forward (east is 45 deg off the normal too);
    # flying west is backward.
    gt.new_flight()
    _cross(gt, T0_S + 2.0, c + 0.3 * right, np.array([0.0, 1.0, 0.0]))
    _cross(gt, T0_S + 3.0, c + 0.3 * right, np.array([0.0, -1.0, 0.0]))
    assert [(q.outcome, q.direction) for q in gt.gate_passes[1:]] == [("passed", 1),
                                                                      ("backward", -1)]


def test_off_centre_and_backward_crossings_of_the_target_are_collisions():
    course = load_bundled_course("slalom", v2_geometry=True)
    gates = sample_gates(course, np.random.default_rng(0), 1)
    gt = GroundTruth(course, gates, T0_S)
    R = gateframe.rotation(gates.heading_rad[0], gates.tilt_rad[0])
    c = gates.centres_m(0.0)[0]
    # Gate 0 crossed forward 0.6 m to the right in its face: off centre (reach 0.4 m), inside
    # the 1.5 m opening.
    _cross(gt, T0_S + 1.0, c[0] + 0.6 * R[0, :, 1], R[0, :, 0])
    p = gt.gate_passes[-1]
    assert (p.outcome, p.reached, p.inside_opening) == ("off_centre", False, True)
    assert p.offset_m == pytest.approx((0.0, 0.6, 0.0), abs=1e-9)
    (col,) = gt.collisions
    assert col["kind"] == "gate_off_centre" and col["gate_index"] == 0
    assert col["miss_m"] == pytest.approx(0.6, abs=1e-9)
    assert gt.target == 0  # not passed: still the target
    # Back through it (the right way round this time: through the centre, backwards).
    _cross(gt, T0_S + 2.0, c[0], -R[0, :, 0])
    assert gt.gate_passes[-1].outcome == "backward" and gt.gate_passes[-1].direction == -1
    assert [c_["kind"] for c_ in gt.collisions] == ["gate_off_centre", "gate_backward"]
    # A later gate's plane crossed off centre while gate 0 is the target: a crossing, no
    # collision (its plane is unbounded; the target is what counts).
    _cross(gt, T0_S + 3.0, c[2] + 3.0 * R[2, :, 1], R[2, :, 0])
    assert gt.gate_passes[-1].gate_index == 2 and gt.gate_passes[-1].outcome == "off_centre"
    assert len(gt.collisions) == 2
    # Passing gate 0 makes gate 1 the target; a reset makes gate 0 the target again.
    _cross(gt, T0_S + 4.0, c[0], R[0, :, 0])
    assert gt.gate_passes[-1].outcome == "passed" and gt.target == 1
    gt.new_flight()
    assert gt.target == 0


def test_a_pass_along_a_tilted_normal():
    """A gate tilted 30 deg (flown through climbing): crossing its plane along the tilted normal
    through the centre is a pass; a level path through a point 0.5 m up its face is off centre,
    with the offset in the gate's tilted face."""
    course = load_bundled_course("slalom", v2_geometry=True)
    gates = sample_gates(course, np.random.default_rng(0), 1)
    gates.tilt_rad[0, 0] = math.radians(30.0)
    gt = GroundTruth(course, gates, T0_S)
    R = gates.rotations(0.0)[0, 0]
    n = R[:, 0]
    assert n[2] == pytest.approx(-0.5)  # the normal climbs: -sin 30 in NED z
    c = gates.centres_m(0.0)[0, 0]
    _cross(gt, T0_S + 1.0, c, n)
    assert gt.gate_passes[-1].outcome == "passed" and gt.target == 1
    gt.new_flight()
    up_face = c - 0.5 * R[:, 2]  # 0.5 m "up" the tilted face (gate -z)
    level = np.array([n[0], n[1], 0.0])
    _cross(gt, T0_S + 2.0, up_face, level)
    p = gt.gate_passes[-1]
    assert p.outcome == "off_centre" and p.direction == 1
    assert p.offset_m == pytest.approx((0.0, 0.0, -0.5), abs=1e-9)
    assert p.miss_m == pytest.approx(0.5, abs=1e-9)
    # A level path along the gate's face (parallel to its plane) never crosses it.
    n_before = len(gt.gate_passes)
    _cross(gt, T0_S + 3.0, c - 0.2 * n, R[:, 1])
    assert len(gt.gate_passes) == n_before


def test_v1_course_crossings_are_the_x_plane_crossings():
    """On the v1 thesis course the normal is north: the crossing of x = the pivot's x, as before
    (its time and point interpolated, the miss against the swinging centre at that instant)."""
    course = load_course()
    gates = sample_gates(course, np.random.default_rng(7), 1)
    gt = GroundTruth(course, gates, T0_S)
    x0 = course.gates[0].pivot_m[0]
    gt.step(T0_S + 1.0, np.array([x0 - 0.02, 0.1, -2.4]), flying=True)
    gt.step(T0_S + 1.01, np.array([x0 + 0.03, 0.1, -2.4]), flying=True)
    (p,) = gt.gate_passes
    assert p.t_s == pytest.approx(T0_S + 1.004) and p.position_m[0] == pytest.approx(x0)
    centre = gates.centres_m(1.004)[0, 0]
    assert p.miss_m == pytest.approx(float(np.linalg.norm(np.array(p.position_m) - centre)),
                                     abs=1e-12)
    assert p.direction == 1 and p.outcome == ("passed" if p.reached else "off_centre")

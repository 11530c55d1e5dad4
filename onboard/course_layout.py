"""Course schema v2's layout rules: where gates may be relative to each other and the world.

The layout rules run only for ``schema = 2`` files (v1 files keep v1's rules, so every v1 file that
loaded before still loads). They work on nominal centres: the pivot plus the middle of the rod
range, upright in the gate's own plane (a static gate's centre):

- gates too close: any two gates' nominal centres at least ``MIN_GATE_SPACING_M`` apart, and at
  least their openings' half-diagonals added;
- the first gate is flown through away from the fixed start (its normal less than 90° off the line
  from ``start.fixed_m`` to it);
- for consecutive gates k-1, k, the line from k-1 to k is less than 90° off both normals: gate k's
  heading does not point the course backwards into gate k-1, and gate k does not lie behind gate
  k-1's plane. For gates that all face north this is v1's "pivot x increases";
- every point a gate's centre can reach (the swing arc for both ends of the rod range) lies in the
  world box.

``layout_problem`` returns the first broken rule as a message naming the field, so this module
needs nothing from ``onboard.course`` at run time.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from onboard import gateframe

if TYPE_CHECKING:
    from onboard.course import Box, Course, Gate

#: Closest two gates' nominal centres may be (and never closer than their half-diagonals added).
MIN_GATE_SPACING_M = 3.0
# A direction counts as "ahead of" a normal when their cosine exceeds this, so that exactly
# sideways (90°) is refused whatever the rounding.
_AHEAD_COS = 1e-9
_SWING_SAMPLES = 33  # swing angles sampled per rod end for the world-box rule


def layout_problem(course: Course) -> str | None:
    """The first v2 layout rule ``course`` breaks, as a field-named message; None if none."""
    gates = course.gates
    centres = np.array([course.nominal_centre_m(k) for k in range(len(gates))])
    normals = gateframe.normal(np.array([g.heading_rad for g in gates]),
                               np.array([g.tilt_rad for g in gates]))
    for k, g in enumerate(gates):
        problem = _outside_world(g, f"gates[{k}]", course.world) or _too_close(gates, centres, k)
        if problem:
            return problem
    first = centres[0] - np.array(course.start.fixed_m)
    if _cos(first, normals[0]) <= _AHEAD_COS:
        return (f"gates[0].heading_deg: {gates[0].heading_deg:g} faces away from start.fixed_m "
                f"({_angle_deg(first, normals[0]):.0f} deg off the line from the start; must be < 90)")
    for k in range(1, len(gates)):
        d = centres[k] - centres[k - 1]
        if _cos(d, normals[k]) <= _AHEAD_COS:
            return (f"gates[{k}].heading_deg: {gates[k].heading_deg:g} points the course backwards "
                    f"into gates[{k - 1}] ({_angle_deg(d, normals[k]):.0f} deg off the line from "
                    f"gates[{k - 1}]; must be < 90)")
        if _cos(d, normals[k - 1]) <= _AHEAD_COS:
            return (f"gates[{k}].{gates[k].position_field}: lies behind gates[{k - 1}] "
                    f"({_angle_deg(d, normals[k - 1]):.0f} deg off gates[{k - 1}]'s normal; "
                    "must be < 90)")
    return None


def _outside_world(g: Gate, where: str, world: Box) -> str | None:
    for p in centre_reach_m(g):
        if not world.contains(p):
            what = "the gate's centre reaches" if g.swinging else "centre"
            return f"{where}.{g.position_field}: {what} {_fmt(p)}, outside the world box"
    return None


def _too_close(gates: tuple[Gate, ...], centres: np.ndarray, k: int) -> str | None:
    for j in range(k):
        gap_m = float(np.linalg.norm(centres[k] - centres[j]))
        need_m = max(MIN_GATE_SPACING_M, (gates[k].opening_m + gates[j].opening_m) / math.sqrt(2.0))
        if gap_m < need_m:
            return (f"gates[{k}].{gates[k].position_field}: gates too close: {gap_m:.2f} m from "
                    f"gates[{j}], need at least {need_m:.2f} m")
    return None


def centre_reach_m(g: Gate) -> np.ndarray:
    """(K, 3) points a gate's centre can reach: its swing arc sampled for both ends of the rod
    range, from -Θmax to +Θmax (the pivot itself for a static gate)."""
    theta = np.linspace(-g.amplitude_rad[1], g.amplitude_rad[1], _SWING_SAMPLES)
    rods = np.array(g.rod_length_m)[:, None]
    return gateframe.swing_centre_m(np.array(g.pivot_m), g.heading_rad, g.tilt_rad, rods,
                                    theta[None, :]).reshape(-1, 3)


def _cos(a: np.ndarray, b: np.ndarray) -> float:
    na = float(np.linalg.norm(a))
    return float(a @ b) / na if na > 0.0 else 0.0


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, _cos(a, b)))))


def _fmt(p: np.ndarray) -> str:
    return "(" + ", ".join(f"{float(v):.2f}" for v in p) + ")"

"""Gate-frame geometry for course schema v2: pure numpy functions, batched over leading axes.

Frames.
- World: the NED course frame (x north, y east, z down; z = 0 is the ground).
- Gate frame: origin at the gate's centre (or, for the rotation alone, its pivot); x along the
  gate's normal, the direction it is flown through; y to the flyer's right in the gate's face;
  z down in the face (z = x × y, so the frame is right-handed like the body's FRD).

The gate-to-world rotation is ``R = Rz(heading) · Ry(tilt) · Rx(swing)``: the heading yaws the
normal about world z (0 = north, +90° = east), the tilt pitches it about the gate's y axis
(positive raises the normal, so the gate is flown through climbing), and the swing turns the gate
about its own normal, in its own plane. The columns of ``R`` are the gate's axes in world
coordinates, ``p_world = origin + R @ p_gate``. The y axis is always horizontal, whatever the tilt.

A swinging gate hangs from its pivot on a rod of length L, pointing up in the gate's face (an
inverted pendulum): ``c(t) = pivot + R(heading, tilt) @ (0, L sin θ, -L cos θ)`` with
``θ(t) = Θ sin(ω t + φ)``. At heading = tilt = 0 every function here gives schema v1's geometry
exactly: v1's ``c = pivot + L (0, sin θ, -cos θ)`` and the mock camera's gate rotation ``Rx(θ)``.

Shapes: angles are arrays of any shape ``S``; points are ``S + (3,)``; rotations ``S + (3, 3)``.
Arguments broadcast against each other like numpy arithmetic. Nothing here reads a course file.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

ArrayLike = np.ndarray | float

#: ``Crossing.outcome`` codes.
NO_CROSSING, PASSED, OFF_CENTRE, BACKWARD = 0, 1, 2, 3
OUTCOME_NAMES = ("none", "passed", "off_centre", "backward")


def _f64(a: ArrayLike) -> np.ndarray:
    return np.asarray(a, dtype=np.float64)


def rotation(heading_rad: ArrayLike, tilt_rad: ArrayLike = 0.0, swing_rad: ArrayLike = 0.0) -> np.ndarray:
    """Gate-to-world rotations ``S + (3, 3)``: ``Rz(heading) Ry(tilt) Rx(swing)``."""
    h, t, s = np.broadcast_arrays(*(_f64(a) for a in (heading_rad, tilt_rad, swing_rad)))
    ch, sh, ct, st, cs, ss = np.cos(h), np.sin(h), np.cos(t), np.sin(t), np.cos(s), np.sin(s)
    out = np.empty((*h.shape, 3, 3))
    # The ZYX product written out (aircraft yaw-pitch-roll): the normal is (ch ct, sh ct, -st).
    out[..., 0, 0] = ch * ct
    out[..., 1, 0] = sh * ct
    out[..., 2, 0] = -st
    out[..., 0, 1] = -sh * cs + ch * st * ss
    out[..., 1, 1] = ch * cs + sh * st * ss
    out[..., 2, 1] = ct * ss
    out[..., 0, 2] = sh * ss + ch * st * cs
    out[..., 1, 2] = -ch * ss + sh * st * cs
    out[..., 2, 2] = ct * cs
    return out


def normal(heading_rad: ArrayLike, tilt_rad: ArrayLike = 0.0) -> np.ndarray:
    """Unit normals ``S + (3,)``: the direction a gate is flown through."""
    h, t = np.broadcast_arrays(_f64(heading_rad), _f64(tilt_rad))
    return np.stack([np.cos(h) * np.cos(t), np.sin(h) * np.cos(t), -np.sin(t)], axis=-1)


def to_gate(p_world_m: np.ndarray, origin_m: np.ndarray, R: np.ndarray) -> np.ndarray:
    """World points ``(..., 3)`` in the gate frame at ``origin_m`` with rotation ``R``: R^T (p - o)."""
    d = np.asarray(p_world_m, dtype=np.float64) - np.asarray(origin_m, dtype=np.float64)
    return np.einsum("...ji,...j->...i", R, d)


def to_world(p_gate_m: np.ndarray, origin_m: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Gate-frame points ``(..., 3)`` in the world: o + R p."""
    p = np.asarray(p_gate_m, dtype=np.float64)
    return np.asarray(origin_m, dtype=np.float64) + np.einsum("...ij,...j->...i", R, p)


def vector_to_gate(v_world: np.ndarray, R: np.ndarray) -> np.ndarray:
    """A world vector (velocity, offset) ``(..., 3)`` in gate axes: R^T v."""
    return np.einsum("...ji,...j->...i", R, np.asarray(v_world, dtype=np.float64))


def relative_pose(origin_a_m: np.ndarray, R_a: np.ndarray, origin_b_m: np.ndarray,
                  R_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gate b's pose in gate a's frame: (b's origin in a's frame ``(..., 3)``, R_a^T R_b
    ``(..., 3, 3)``), e.g. the next gate as seen from the target gate."""
    R_ab = np.einsum("...ji,...jk->...ik", R_a, R_b)
    return to_gate(origin_b_m, origin_a_m, R_a), R_ab


def swing_angle_rad(amplitude_rad: ArrayLike, omega_rad_s: ArrayLike, phase_rad: ArrayLike,
                    t_s: ArrayLike) -> np.ndarray:
    """θ(t) = Θ sin(ω t + φ)."""
    return _f64(amplitude_rad) * np.sin(_f64(omega_rad_s) * _f64(t_s) + _f64(phase_rad))


def swing_centre_m(pivot_m: np.ndarray, heading_rad: ArrayLike, tilt_rad: ArrayLike,
                   rod_length_m: ArrayLike, swing_rad: ArrayLike) -> np.ndarray:
    """Centres ``S + (3,)`` of gates swung by ``swing_rad`` in their own plane about their pivot.

    A static gate is the case ``rod_length_m = 0`` (the centre is the pivot) or ``swing = 0``.
    """
    R = rotation(heading_rad, tilt_rad)
    L = np.asarray(rod_length_m, dtype=np.float64)[..., None]
    s = np.asarray(swing_rad, dtype=np.float64)[..., None]
    return np.asarray(pivot_m, dtype=np.float64) + L * (np.sin(s) * R[..., :, 1] - np.cos(s) * R[..., :, 2])


def swing_velocity_m_s(heading_rad: ArrayLike, tilt_rad: ArrayLike, rod_length_m: ArrayLike,
                       amplitude_rad: ArrayLike, omega_rad_s: ArrayLike, phase_rad: ArrayLike,
                       t_s: ArrayLike) -> np.ndarray:
    """Centre velocities ``S + (3,)``: L θ' (cos θ y + sin θ z), θ' = Θ ω cos(ω t + φ)."""
    R = rotation(heading_rad, tilt_rad)
    arg = np.asarray(omega_rad_s) * np.asarray(t_s) + np.asarray(phase_rad)
    th = np.asarray(amplitude_rad) * np.sin(arg)
    th_dot = np.asarray(amplitude_rad) * np.asarray(omega_rad_s) * np.cos(arg)
    k = (np.asarray(rod_length_m) * th_dot)[..., None]
    return k * (np.cos(th)[..., None] * R[..., :, 1] + np.sin(th)[..., None] * R[..., :, 2])


def marker_corners_gate(centres_yz_m: np.ndarray, size_m: float) -> np.ndarray:
    """``(M, 4, 3)`` corners of square markers centred at ``centres_yz_m`` (M, 2) in the gate's
    face (x = 0), in ArUco's TL, TR, BR, BL order as seen by a drone flying through (looking +x:
    image right = +y, image down = +z); ``size_m`` is the side of the black square."""
    c = np.asarray(centres_yz_m, dtype=np.float64).reshape(-1, 2)
    h = 0.5 * float(size_m)
    dy = np.array([-h, h, h, -h])
    dz = np.array([-h, -h, h, h])
    out = np.zeros((c.shape[0], 4, 3))
    out[..., 1] = c[:, 0:1] + dy
    out[..., 2] = c[:, 1:2] + dz
    return out


def marker_corners_world(centre_m: np.ndarray, R: np.ndarray, corners_gate_m: np.ndarray) -> np.ndarray:
    """Marker corners ``S + (M, 4, 3)`` in the world for gates at ``centre_m`` ``S + (3,)`` with the
    (swung) rotation ``R`` ``S + (3, 3)``; ``corners_gate_m`` from :func:`marker_corners_gate`."""
    centre = np.asarray(centre_m, dtype=np.float64)[..., None, None, :]
    rot = np.asarray(R, dtype=np.float64)[..., None, None, :, :]
    return centre + np.einsum("...ij,...j->...i", rot, corners_gate_m)


class Crossing(NamedTuple):
    """What a segment p0 -> p1 did at a gate's plane (arrays of the batch shape ``S``)."""

    outcome: np.ndarray  # NO_CROSSING, PASSED, OFF_CENTRE or BACKWARD (int8)
    frac: np.ndarray  # where along the segment the plane was crossed, [0, 1]; NaN if it was not
    offset_m: np.ndarray  # S + (3,): crossing point minus the centre then, in gate axes; NaN if none
    miss_m: np.ndarray  # |offset_m|; NaN if not crossed


def crossing(p0_m: np.ndarray, p1_m: np.ndarray, centre0_m: np.ndarray, centre1_m: np.ndarray,
             R: np.ndarray, reach_radius_m: float) -> Crossing:
    """The pass test between two consecutive positions ``p0_m`` -> ``p1_m`` ``S + (3,)``.

    The gate's plane goes through ``centre0_m`` with normal ``R[..., :, 0]``; its centre moves
    linearly from ``centre0_m`` to ``centre1_m`` over the segment (a swinging gate moves in its own
    plane, so the plane itself stays put). Going from the front (gate x < 0) to the plane or
    beyond (x >= 0) is a forward crossing: ``PASSED`` when the crossing point is within
    ``reach_radius_m`` of the centre at that instant, else ``OFF_CENTRE`` (a collision). Going the
    other way is ``BACKWARD``; staying on one side is ``NO_CROSSING``. Offsets are in the axes of
    ``R``: pass a swung rotation to get them in the gate's own (swung) face.
    """
    p0 = np.asarray(p0_m, dtype=np.float64)
    p1 = np.asarray(p1_m, dtype=np.float64)
    c0 = np.asarray(centre0_m, dtype=np.float64)
    c1 = np.asarray(centre1_m, dtype=np.float64)
    n = np.asarray(R, dtype=np.float64)[..., :, 0]
    x0 = np.sum((p0 - c0) * n, axis=-1)
    x1 = np.sum((p1 - c0) * n, axis=-1)
    forward = (x0 < 0.0) & (x1 >= 0.0)
    backward = (x0 >= 0.0) & (x1 < 0.0)
    crossed = forward | backward
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(crossed, x0 / np.where(crossed, x0 - x1, 1.0), np.nan)
    f = frac[..., None]
    hit = p0 + f * (p1 - p0)
    centre = c0 + f * (c1 - c0)
    offset = vector_to_gate(hit - centre, np.broadcast_to(R, (*hit.shape, 3)))
    miss = np.sqrt(np.sum(offset * offset, axis=-1))
    outcome = np.full(np.shape(frac), NO_CROSSING, dtype=np.int8)
    outcome[forward & (miss <= reach_radius_m)] = PASSED
    outcome[forward & ~(miss <= reach_radius_m)] = OFF_CENTRE
    outcome[backward] = BACKWARD
    return Crossing(outcome, frac, offset, miss)

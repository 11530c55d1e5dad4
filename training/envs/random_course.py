"""Random courses for contract v2 (issue 12): one course per seed, drawn from a documented
distribution, every one a valid schema-v2 course (``onboard.course``'s checks run on it).

The distribution (docs/course.md, "Random courses"):

* 2-6 gates (uniform), each a square 1.5 m opening with four 0.5 m markers (ids 4k..4k+3), the
  thesis' marker layout;
* the start is the thesis' (fixed point (0, 0, -2.5) m, the random region 3 x 5 x 2 m around it);
* gate 1's heading is uniform in [-45, 45] deg, every next one turns by a uniform [-90, 90] deg;
* gate k sits 5-12 m (uniform) from gate k-1 (gate 1: from the start), along the mean of the two
  headings (gate 1: of its heading and north), so every normal is at most 45 deg off the line
  from the previous gate and the direction rules of docs/course.md "Validation" hold;
* each gate swings with probability 0.4 (upright, its pivot on the ground, the thesis' rod 2-3 m,
  amplitude 0.15-0.45 rad, phase 0-2 pi and the course's ω 0.45-0.90 rad/s); a static gate's centre is
  at an altitude uniform in [1.5, 3.5] m and it is tilted with probability 0.3 (uniform in
  [-20, 20] deg); the nominal centres climb or sink at most 1 m per gate;
* a placement closer than the layout rule's spacing to an earlier gate is redrawn (up to 50
  times, then the whole course is redrawn from the same generator);
* the world box is the box around the start region and everything the gates can reach, 4 m
  wider on every side (6 m up), and z <= 0 (the ground).

Seeds: a course is a pure function of its seed. Training draws seeds from
``[0, HELDOUT_SEED_MIN)``; held-out evaluation from ``[HELDOUT_SEED_MIN, HELDOUT_SEED_MAX)``, never
drawn in training.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from onboard import course_layout
from onboard.course import Box, Camera, Course, Gate, MarkerLayout, Start

MIN_GATES, MAX_GATES = 2, 6
SPACING_M = (5.0, 12.0)
FIRST_HEADING_DEG = 45.0
TURN_DEG = 90.0
SWING_PROBABILITY = 0.4
TILT_PROBABILITY = 0.3
TILT_DEG = 20.0
ALTITUDE_M = (1.5, 3.5)
CLIMB_PER_GATE_M = 1.0
ROD_M = (2.0, 3.0)
AMPLITUDE_RAD = (0.15, 0.45)
PHASE_RAD = (0.0, 2.0 * math.pi)
OMEGA_RAD_S = (0.45, 0.90)
OPENING_M = 1.5
MARKER_SIZE_M = 0.5
MARKER_CENTRES_M = ((-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0))
START_M = (0.0, 0.0, -2.5)
START_BOX_M = ((-2.0, -2.5, -3.5), (1.0, 2.5, -1.5))
WORLD_MARGIN_M = 4.0
WORLD_MARGIN_UP_M = 6.0
#: Course seeds at or above this are held out: training never draws them.
HELDOUT_SEED_MIN = 1_000_000
HELDOUT_SEED_MAX = 2_000_000
_PLACEMENT_TRIES = 50


def seed_range(held_out: bool) -> tuple[int, int]:
    """The [lo, hi) course seeds of training (False) or of held-out evaluation (True)."""
    return (HELDOUT_SEED_MIN, HELDOUT_SEED_MAX) if held_out else (0, HELDOUT_SEED_MIN)


def _markers(k: int) -> MarkerLayout:
    return MarkerLayout("DICT_4X4_50", tuple(range(4 * k, 4 * k + 4)), MARKER_SIZE_M,
                        MARKER_CENTRES_M)


def _gate(k: int, centre: np.ndarray, heading_deg: float, swinging: bool,
          rng: np.random.Generator) -> Gate:
    """Gate ``k`` whose nominal centre is ``centre``: swinging (its pivot on the ground below
    the centre) or static."""
    if swinging:
        pivot = (float(centre[0]), float(centre[1]), 0.0)
        return Gate(k + 1, OPENING_M, pivot, ROD_M, AMPLITUDE_RAD, PHASE_RAD, OMEGA_RAD_S,
                    _markers(k), heading_deg=heading_deg, tilt_deg=0.0, swinging=True)
    tilt = float(rng.uniform(-TILT_DEG, TILT_DEG)) if rng.random() < TILT_PROBABILITY else 0.0
    zero = (0.0, 0.0)
    return Gate(k + 1, OPENING_M, tuple(float(v) for v in centre), zero, zero, zero, zero,
                _markers(k), heading_deg=heading_deg, tilt_deg=tilt, swinging=False)


def _min_spacing_m() -> float:
    """The layout rule's spacing for two of these gates (``course_layout._too_close``)."""
    return max(course_layout.MIN_GATE_SPACING_M, 2.0 * OPENING_M / math.sqrt(2.0))


def _draw_centres(rng: np.random.Generator, n: int
                  ) -> tuple[list[np.ndarray], list[float], list[bool]] | None:
    """Nominal centres, headings (deg, unwrapped) and swinging flags of ``n`` gates, or None
    when a placement failed."""
    spacing = _min_spacing_m() + 0.5
    centres: list[np.ndarray] = []
    headings: list[float] = []
    swinging: list[bool] = []
    prev_c = np.array(START_M)
    prev_h = 0.0
    for k in range(n):
        for _ in range(_PLACEMENT_TRIES):
            limit = FIRST_HEADING_DEG if k == 0 else TURN_DEG
            h = prev_h + float(rng.uniform(-limit, limit))
            along = math.radians(0.5 * (prev_h + h))
            s = float(rng.uniform(*SPACING_M))
            swings = bool(rng.random() < SWING_PROBABILITY)
            alt = float(rng.uniform(*ALTITUDE_M))
            z = float(np.clip(-alt, prev_c[2] - CLIMB_PER_GATE_M, prev_c[2] + CLIMB_PER_GATE_M))
            if swings:  # upright on the ground: the centre at rest is the mid rod up
                z = -0.5 * (ROD_M[0] + ROD_M[1])
            c = np.array([prev_c[0] + s * math.cos(along), prev_c[1] + s * math.sin(along), z])
            if all(np.linalg.norm(c - o) >= spacing for o in centres[:-1]) and (
                    k == 0 or np.linalg.norm(c - centres[-1]) >= spacing):
                break
        else:
            return None
        centres.append(c)
        headings.append(h)
        swinging.append(swings)
        prev_c, prev_h = c, h
    return centres, headings, swinging


def _world(gates: list[Gate]) -> Box:
    """The box around the start region and every point the gates can reach, with margins."""
    p = np.concatenate([np.array(START_BOX_M)] + [course_layout.centre_reach_m(g) for g in gates])
    lo = p.min(axis=0) - np.array([WORLD_MARGIN_M, WORLD_MARGIN_M, WORLD_MARGIN_UP_M])
    hi = p.max(axis=0) + WORLD_MARGIN_M
    hi[2] = 0.0
    # Rounded outwards to the millimetre: the file stays short and every point stays inside.
    return Box(tuple(math.floor(v * 1e3) / 1e3 for v in lo),
               tuple(math.ceil(v * 1e3) / 1e3 for v in hi))


@lru_cache(maxsize=65536)
def random_course(seed: int) -> Course:
    """The course of ``seed`` (validated: building a schema-2 ``Course`` runs every check)."""
    if not 0 <= int(seed) < HELDOUT_SEED_MAX:
        raise ValueError(f"seed: must be in [0, {HELDOUT_SEED_MAX}), got {seed}")
    rng = np.random.default_rng([0x6B66726C, int(seed)])  # "kfrl": its own stream per seed
    while True:
        n = int(rng.integers(MIN_GATES, MAX_GATES + 1))
        drawn = _draw_centres(rng, n)
        if drawn is not None:
            break
    # Headings are drawn unwrapped (the mean rule needs that); the file's are in [-180, 180).
    gates = [_gate(k, c, (h + 180.0) % 360.0 - 180.0, sw, rng)
             for k, (c, h, sw) in enumerate(zip(*drawn, strict=True))]
    start = Start(START_M, Box(*START_BOX_M))
    return Course(f"random-{int(seed)}", tuple(gates), Camera(fov_v_deg=73.74), _world(gates),
                  start, schema=2)

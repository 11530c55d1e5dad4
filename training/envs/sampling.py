"""New episodes for many copies at once: the draws of ``sitl.world.sample_gates``,
``sample_starts`` and ``VehicleBatch.reset``, one generator call per copy.

Each copy owns its generator (``GatesCore.rngs``), so a vectorised reset cannot share one draw
across copies. But ``Generator.random(k)`` and ``Generator.uniform(lo, hi)`` both read the same
stream of doubles (one ``next_double`` each; ``uniform`` returns ``lo + (hi - lo) * u``). So one
block of ``k`` uniforms per copy, mapped in the order the per-episode samplers consume them, is
bit for bit what ``sample_gates(course, rng, 1)``, ``sample_starts(course, rng, 1)`` and
``VehicleBatch.reset(..., rng)`` would have drawn one copy at a time, and leaves the generator in
the same state (tests/training/test_vec_env.py compares both exactly). The order:

* ``sample_gates``, dynamic gates: rod length, amplitude, omega (unless ``omega_rad_s`` fixes
  it), phase, each one uniform per gate; static gates draw nothing;
* ``sample_starts``, random start: x, y, z; a fixed start draws nothing;
* ``VehicleBatch._set_params`` with randomisation: dead time, omega, gain and tau factors, one
  ``rng.uniform`` each; ``_Predrawn`` hands it the pre-drawn columns.
"""

from __future__ import annotations

import numpy as np

from onboard.contract import Scenario
from onboard.course import Course
from sitl.world import GateMotions

#: ``sample_gates``' draws, in its order (omega only when not fixed).
SWING_FIELDS = ("rod_length_m", "amplitude_rad", "omega_rad_s", "phase_rad")
#: ``VehicleBatch``'s randomisation draws, in its order: one ``rng.uniform`` call each.
VEHICLE_FACTORS = ("dead_time_s", "omega_scale", "gain_scale", "tau_scale")


class _Predrawn:
    """Stands in for the generator ``VehicleBatch.reset`` draws its randomisation from: each
    ``uniform(low, high, size)`` call gets ``low + (high - low) * u`` from the next column of
    the rows' pre-drawn uniforms ``u`` (m, 4)."""

    def __init__(self, u: np.ndarray) -> None:
        self._u = u
        self._col = 0

    def uniform(self, low: float, high: float, size: tuple[int, ...] | int) -> np.ndarray:
        col = self._u[:, self._col]
        self._col += 1
        return (low + (high - low) * col).reshape(size)


class EpisodeSampler:
    """Gate swings, starts and vehicle randomisation of new episodes for one world variant."""

    def __init__(self, course: Course, scenario: Scenario, omega_rad_s: float | None,
                 randomise: bool) -> None:
        gates = course.gates
        self.n_gates = len(gates)
        self.omega_rad_s = omega_rad_s
        self.dynamic = scenario.gates == "dynamic"
        self.random_start = scenario.start == "random"
        self.randomise = bool(randomise)
        self.pivots_m = np.array([gt.pivot_m for gt in gates])
        self.mid_rod_m = np.array([sum(gt.rod_length_m) / 2 for gt in gates])
        drawn = [f for f in SWING_FIELDS if f != "omega_rad_s" or omega_rad_s is None]
        self.swing_lo = [np.array([getattr(gt, f)[0] for gt in gates]) for f in drawn]
        self.swing_hi = [np.array([getattr(gt, f)[1] for gt in gates]) for f in drawn]
        self.fixed_start_m = np.array(course.start.fixed_m)
        self.start_lo = np.array(course.start.random.min_m)
        self.start_hi = np.array(course.start.random.max_m)
        self.n_swing = len(drawn) * self.n_gates if self.dynamic else 0
        self.n_start = 3 if self.random_start else 0
        self.n_vehicle = len(VEHICLE_FACTORS) if self.randomise else 0

    def draw(self, rngs: list[np.random.Generator]
             ) -> tuple[GateMotions, np.ndarray, _Predrawn | None]:
        """For ``m = len(rngs)`` new episodes: their gates (m, G), starts (m, 3), and the
        stand-in generator to pass to ``VehicleBatch.reset`` (None: no randomisation)."""
        m = len(rngs)
        k = self.n_swing + self.n_start + self.n_vehicle
        u = np.stack([rng.random(k) for rng in rngs]) if k else np.zeros((m, 0))
        gates = self._gates(u[:, : self.n_swing], m)
        if self.random_start:
            lo, hi = self.start_lo, self.start_hi
            start = lo + (hi - lo) * u[:, self.n_swing : self.n_swing + 3]
        else:
            start = np.broadcast_to(self.fixed_start_m, (m, 3)).copy()
        vehicle = _Predrawn(u[:, self.n_swing + self.n_start :]) if self.randomise else None
        return gates, start, vehicle

    def _gates(self, u: np.ndarray, m: int) -> GateMotions:
        g = self.n_gates
        pivot = np.broadcast_to(self.pivots_m, (m, g, 3)).copy()
        if not self.dynamic:  # sample_gates' static gates: mid-length rods, no swing
            rod = np.broadcast_to(self.mid_rod_m, (m, g)).copy()
            return GateMotions(pivot, rod, np.zeros((m, g)), np.zeros((m, g)), np.zeros((m, g)))
        lo, hi = self.swing_lo, self.swing_hi
        cols = [lo[j] + (hi[j] - lo[j]) * u[:, j * g : (j + 1) * g] for j in range(len(lo))]
        if self.omega_rad_s is None:
            rod, amp, omega, phase = cols
        else:
            rod, amp, phase = cols
            omega = np.full((m, g), self.omega_rad_s)
        return GateMotions(pivot, rod, amp, omega, phase)

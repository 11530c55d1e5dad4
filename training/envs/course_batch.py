"""``CourseBatch``: one course per copy of the v2 world, as arrays padded to a fixed gate count.

A copy whose course has fewer gates than the slots repeats its last gate in the spare slots
(same pose and swing ranges): a padded slot is never a target (``n_gates`` stops the copy at its
own last gate) and never in the way (it is where the last gate is).
"""

from __future__ import annotations

import numpy as np

from onboard import gateframe
from onboard.course import Course

#: The swing ranges in ``GatesCoreV2``'s draw order.
SWING_RANGES = ("rod_length_m", "amplitude_rad", "omega_rad_s", "phase_rad")


class CourseBatch:
    """Per-copy course arrays: (N, G) angles and flags, (N, G, 3) points, (N, G, 3, 3)
    rotations (nominal: no swing), (N, 4, G) swing range bounds, (N, 3) boxes and starts."""

    def __init__(self, n: int, n_slots: int) -> None:
        g = n_slots
        self.n_slots = g
        self.course: list[Course | None] = [None] * n
        self.n_gates = np.ones(n, dtype=np.int64)
        self.pivot_m = np.zeros((n, g, 3))
        self.nominal_m = np.zeros((n, g, 3))
        self.heading_rad = np.zeros((n, g))
        self.tilt_rad = np.zeros((n, g))
        self.swinging = np.zeros((n, g), dtype=bool)
        self.rotation = np.broadcast_to(np.eye(3), (n, g, 3, 3)).copy()
        self.swing_lo = np.zeros((n, 4, g))
        self.swing_hi = np.zeros((n, 4, g))
        self.world_lo = np.zeros((n, 3))
        self.world_hi = np.zeros((n, 3))
        self.start_fixed = np.zeros((n, 3))
        self.start_lo = np.zeros((n, 3))
        self.start_hi = np.zeros((n, 3))

    def fill(self, mask: np.ndarray, courses: list[Course]) -> None:
        """Copies ``mask`` (in row order) now fly ``courses`` (one per true row)."""
        rows = np.flatnonzero(mask)
        for i, c in zip(rows, courses, strict=True):
            if self.course[i] is not c:
                self._fill_row(int(i), c)

    def _fill_row(self, i: int, c: Course) -> None:
        g = len(c.gates)
        if g > self.n_slots:
            raise ValueError(f"course {c.name!r}: {g} gates, only {self.n_slots} slots")
        slot = [min(k, g - 1) for k in range(self.n_slots)]
        gates = [c.gates[k] for k in slot]
        self.course[i] = c
        self.n_gates[i] = g
        self.pivot_m[i] = [gt.pivot_m for gt in gates]
        self.nominal_m[i] = [c.nominal_centre_m(k) for k in slot]
        self.heading_rad[i] = [gt.heading_rad for gt in gates]
        self.tilt_rad[i] = [gt.tilt_rad for gt in gates]
        self.swinging[i] = [gt.swinging for gt in gates]
        self.rotation[i] = gateframe.rotation(self.heading_rad[i], self.tilt_rad[i])
        for j, name in enumerate(SWING_RANGES):
            self.swing_lo[i, j] = [getattr(gt, name)[0] for gt in gates]
            self.swing_hi[i, j] = [getattr(gt, name)[1] for gt in gates]
        self.world_lo[i], self.world_hi[i] = c.world.min_m, c.world.max_m
        self.start_fixed[i] = c.start.fixed_m
        self.start_lo[i], self.start_hi[i] = c.start.random.min_m, c.start.random.max_m

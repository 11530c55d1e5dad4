"""What really happened in a mock flight: setpoints received, the true trajectory, gate passes,
collisions and mode changes. Queryable while running, written to ``--out DIR`` at exit as
``summary.json``, ``trajectory.csv`` and ``setpoints.csv``.

Times are host ``time.monotonic()`` seconds (the clock the daemon and the camera stamps share);
``t0_monotonic_s`` in the summary is the mock's start, where the gates' swing time is zero.
A setpoint has two: ``t_s``, when the mock read and acted on it (the clock of its failsafes and
of every other record), and ``t_kernel_s``, when it reached the mock's socket (the kernel's
receive timestamp on the same clock; equal to ``t_s`` where the kernel gives none). Intervals
between setpoints are the sender's on ``t_kernel_s``: ``t_s`` adds the mock's own scheduling.

A gate crossing is recorded when the vehicle crosses a gate's plane along its normal
(``onboard.gateframe.crossing``; a v1 gate's plane is x = the pivot's x, its normal north), in
either direction, for every gate of the course: the crossing point is interpolated between two
physics steps and compared with the gate's true centre at that instant (its swing evaluated
there, not interpolated). ``offset_m`` is that miss in the gate's own swung axes (x along the
normal, y right and z down in its face). ``outcome``: ``passed`` (forward, within the course's
``reach_radius_m`` of the centre: the thesis' success test), ``off_centre`` (forward, farther)
or ``backward``. ``reached`` = within the reach radius (either direction); ``inside_opening`` =
inside the square opening (|offset y| and |offset z| at most half its side, in the swung face),
i.e. the frame was not hit.

Gates are flown in order: the target is the first gate not yet passed (gate 0 again after a
``reset``). A crossing of the target that is not a pass, off centre or backwards, is also a
collision (``kind`` ``gate_off_centre`` / ``gate_backward``, with the gate, the miss and the
offset): the environment's "crossing off centre is a collision". Crossings of the other gates'
planes (a plane is unbounded: a way back home crosses the gates behind) are recorded as
crossings only.
"""

from __future__ import annotations

import csv
import json
import logging
import math
from collections import deque
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from onboard import gateframe
from onboard.course import Course
from sitl.world import GateMotions

log = logging.getLogger(__name__)

MAX_SETPOINTS = 200_000  # ~2.8 h at 20 Hz; older ones are dropped (and counted)
MAX_TRAJECTORY = 500_000  # ~2.8 h at 50 Hz

SETPOINT_FIELDS = (
    "t_s", "type_mask", "frame", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s",
    "afx_m_s2", "afy_m_s2", "afz_m_s2", "yaw_rad", "yaw_rate_rad_s", "sysid", "compid",
    "t_kernel_s",
)
TRAJECTORY_FIELDS = (
    "t_s", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s", "yaw_rad", "mode", "armed",
)


@dataclass(frozen=True)
class GatePass:
    gate_index: int
    t_s: float
    position_m: tuple[float, float, float]
    centre_m: tuple[float, float, float]
    miss_m: float
    reached: bool
    inside_opening: bool
    direction: int  # +1 crossing along the gate's normal (v1: towards +x), -1 backwards
    outcome: str = "passed"  # passed | off_centre | backward (gateframe.OUTCOME_NAMES)
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the miss in the gate's swung axes


class GroundTruth:
    """Recorder; every method is called with the mock's lock held (not thread-safe itself)."""

    def __init__(self, course: Course, gates: GateMotions, t0_monotonic_s: float) -> None:
        self.course = course
        self.gates = gates
        self.t0_monotonic_s = t0_monotonic_s
        self.setpoints: deque[tuple] = deque(maxlen=MAX_SETPOINTS)
        self.setpoints_total = 0
        self.trajectory: deque[tuple] = deque(maxlen=MAX_TRAJECTORY)
        self.gate_passes: list[GatePass] = []
        self.collisions: list[dict[str, Any]] = []
        self.mode_changes: list[dict[str, Any]] = []
        self.events: list[dict[str, Any]] = []
        # The planes: a swinging gate swings in its own plane, through its pivot.
        self._anchor_m = gates.pivot_m[0].copy()
        self._plane_R = gateframe.rotation(gates.heading_rad[0], gates.tilt_rad[0])
        self._normal = np.ascontiguousarray(self._plane_R[:, :, 0])
        self.target: int | None = 0 if course.gates else None
        self._prev_pos: np.ndarray | None = None
        self._prev_t: float | None = None
        self._outside = False

    def new_flight(self) -> None:
        """The vehicle was put back (the control port's ``reset``): gate 0 is the target again,
        and no crossing is made up from the jump."""
        self.target = 0 if self.course.gates else None
        self._prev_pos = self._prev_t = None

    # --- recording --------------------------------------------------------------------------
    def setpoint(self, row: tuple) -> None:
        self.setpoints.append(row)
        self.setpoints_total += 1

    def sample(self, t_s: float, pos_m: np.ndarray, vel_m_s: np.ndarray, yaw_rad: float,
               mode: str, armed: bool) -> None:
        self.trajectory.append((t_s, *map(float, pos_m), *map(float, vel_m_s), yaw_rad, mode,
                                int(armed)))

    def mode_change(self, t_s: float, old: str, new: str, reason: str) -> None:
        self.mode_changes.append({"t_s": t_s, "from": old, "to": new, "reason": reason})

    def event(self, t_s: float, kind: str, text: str) -> None:
        self.events.append({"t_s": t_s, "kind": kind, "text": text})

    def step(self, t_s: float, pos_m: np.ndarray, flying: bool) -> None:
        """Called every physics step with the true position: gate crossings and collisions."""
        pos = np.asarray(pos_m, dtype=np.float64)
        prev, prev_t = self._prev_pos, self._prev_t
        self._prev_pos, self._prev_t = pos.copy(), t_s
        if prev is None or prev_t is None:
            return
        # Which planes the step crossed (a cheap side test every step; gateframe.crossing, the
        # definition, for the few it flags), and where along it (the reach test is redone below
        # against the centre at the crossing instant).
        x0 = np.sum((prev - self._anchor_m) * self._normal, axis=-1)  # crossing()'s own sums
        x1 = np.sum((pos - self._anchor_m) * self._normal, axis=-1)
        near = np.nonzero((x0 < 0.0) != (x1 < 0.0))[0]
        if near.size:
            self._crossings(near, prev, prev_t, pos, t_s)
        outside = flying and not self.course.world.contains(pos)
        if outside and not self._outside:
            self.collisions.append({"t_s": t_s, "kind": "world_box",
                                    "position_m": [float(v) for v in pos]})
            log.info("ground truth: left the world box at %s", np.round(pos, 2))
        self._outside = outside

    def _crossings(self, near: np.ndarray, prev: np.ndarray, prev_t: float, pos: np.ndarray,
                   t_s: float) -> None:
        cr = gateframe.crossing(prev, pos, self._anchor_m[near], self._anchor_m[near],
                                self._plane_R[near], self.course.reach_radius_m)
        for k, gi in enumerate(near):
            if cr.outcome[k] == gateframe.NO_CROSSING:
                continue
            frac = float(cr.frac[k])
            self._gate_pass(int(gi), prev_t + frac * (t_s - prev_t), prev + frac * (pos - prev),
                            -1 if cr.outcome[k] == gateframe.BACKWARD else 1)

    def _gate_pass(self, gi: int, t_s: float, p: np.ndarray, direction: int) -> None:
        t_gate = t_s - self.t0_monotonic_s
        centre = self.gates.centres_m(t_gate)[0, gi]
        offset = gateframe.vector_to_gate(p - centre, self.gates.rotations(t_gate)[0, gi])
        miss = float(np.linalg.norm(offset))
        half = self.course.gates[gi].opening_m / 2
        reached = miss <= self.course.reach_radius_m
        outcome = gateframe.BACKWARD if direction < 0 else (
            gateframe.PASSED if reached else gateframe.OFF_CENTRE)
        gp = GatePass(
            gate_index=gi, t_s=t_s,
            position_m=(float(p[0]), float(p[1]), float(p[2])),
            centre_m=(float(centre[0]), float(centre[1]), float(centre[2])),
            miss_m=miss, reached=reached,
            inside_opening=abs(float(offset[1])) <= half and abs(float(offset[2])) <= half,
            direction=direction, outcome=gateframe.OUTCOME_NAMES[outcome],
            offset_m=(float(offset[0]), float(offset[1]), float(offset[2])),
        )
        self.gate_passes.append(gp)
        log.info("ground truth: gate %d crossed (%s), miss %.3f m, inside %s", gi, gp.outcome,
                 miss, gp.inside_opening)
        if gi != self.target:
            return
        if outcome == gateframe.PASSED:
            self.target = gi + 1 if gi + 1 < len(self.course.gates) else None
            return
        self.collisions.append({"t_s": t_s, "kind": f"gate_{gp.outcome}", "gate_index": gi,
                                "miss_m": miss, "position_m": list(gp.position_m),
                                "offset_m": list(gp.offset_m)})

    # --- queries ----------------------------------------------------------------------------
    def setpoint_dicts(self, since_s: float | None = None) -> list[dict[str, Any]]:
        rows = self.setpoints if since_s is None else (r for r in self.setpoints if r[0] >= since_s)
        return [_finite_dict(SETPOINT_FIELDS, r) for r in rows]

    def trajectory_dicts(self, since_s: float | None = None) -> list[dict[str, Any]]:
        rows = self.trajectory if since_s is None else (r for r in self.trajectory if r[0] >= since_s)
        return [dict(zip(TRAJECTORY_FIELDS, r, strict=True)) for r in rows]

    def summary(self, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        g = self.gates
        out: dict[str, Any] = {
            "t0_monotonic_s": self.t0_monotonic_s,
            "course": self.course.name,
            "frame": "local NED of the vehicle = course frame, origin at the home position",
            "gates": [
                {"index": i, "pivot_m": g.pivot_m[0, i].tolist(),
                 "rod_length_m": float(g.rod_length_m[0, i]),
                 "amplitude_rad": float(g.amplitude_rad[0, i]),
                 "omega_rad_s": float(g.omega_rad_s[0, i]), "phase_rad": float(g.phase_rad[0, i]),
                 "heading_rad": float(g.heading_rad[0, i]), "tilt_rad": float(g.tilt_rad[0, i])}
                for i in range(len(self.course.gates))
            ],
            "next_gate": self.target,
            "setpoints_received": self.setpoints_total,
            "gate_passes": [asdict(p) for p in self.gate_passes],
            "collisions": list(self.collisions),
            "mode_changes": list(self.mode_changes),
            "events": list(self.events),
        }
        if extra:
            out.update(extra)
        return out

    def write(self, out_dir: str | Path, extra: dict[str, Any] | None = None) -> None:
        d = Path(out_dir)
        d.mkdir(parents=True, exist_ok=True)
        (d / "summary.json").write_text(json.dumps(self.summary(extra), indent=2, default=str))
        for name, fields, rows in (("trajectory.csv", TRAJECTORY_FIELDS, self.trajectory),
                                   ("setpoints.csv", SETPOINT_FIELDS, self.setpoints)):
            with open(d / name, "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(fields)
                w.writerows(rows)
        log.info("ground truth written to %s", d)


def _finite_dict(fields: tuple[str, ...], row: tuple) -> dict[str, Any]:
    # JSON has no NaN: an ignored setpoint component (NaN on the wire) becomes null.
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
            for k, v in zip(fields, row, strict=True)}

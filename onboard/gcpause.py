"""Keep the garbage collector's full collections out of the flight.

A full (oldest-generation) collection scans every tracked object in the process and holds the
GIL while it does: tens of milliseconds for the daemon's own heap, more on a small companion
computer or in a host process with a larger heap (the test suite, with torch imported), where
one that fell due mid-flight stalled the control loop past the 100 ms watchdog (F3). The
measured durations are in docs/onboard.md.

So before offboard (the vehicle hovers under PX4's own control, no setpoint is ours yet)
``FlightGc.begin`` runs one full collection, then ``gc.freeze()``: everything alive at that
point moves to the permanent generation, which no later collection scans. During the flight a
collection only looks at objects made since, which are few and short-lived. ``end`` undoes the
freeze, unless the host had frozen objects of its own before (``gc.unfreeze`` cannot tell ours
from theirs, and unfreezing theirs would undo what the host chose).

``gc.callbacks`` time every collection in between; the flight summary reports how many ran
and the longest pause, so a stall can be told apart from a slow collection after the fact.
"""

from __future__ import annotations

import gc
import time
from typing import Any


class FlightGc:
    def __init__(self) -> None:
        self.active = False
        self.froze = False
        self.collect_before_ms = 0.0
        self.frozen_objects = 0
        self.collections = [0, 0, 0]  # per generation, during the flight
        self.max_pause_ms = 0.0
        self._t_start_ns = 0

    def begin(self) -> None:
        if self.active:
            return
        had_frozen = gc.get_freeze_count() > 0
        t0 = time.perf_counter_ns()
        gc.collect()
        self.collect_before_ms = (time.perf_counter_ns() - t0) / 1e6
        gc.freeze()
        self.froze = not had_frozen
        self.frozen_objects = gc.get_freeze_count()
        gc.callbacks.append(self._on_gc)
        self.active = True

    def end(self) -> None:
        if not self.active:
            return
        self.active = False
        if self._on_gc in gc.callbacks:
            gc.callbacks.remove(self._on_gc)
        if self.froze:
            gc.unfreeze()
            self.froze = False

    def _on_gc(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._t_start_ns = time.perf_counter_ns()
            return
        self.collections[info["generation"]] += 1
        pause_ms = (time.perf_counter_ns() - self._t_start_ns) / 1e6
        if pause_ms > self.max_pause_ms:
            self.max_pause_ms = pause_ms

    def summary(self) -> dict[str, Any]:
        return {"collect_before_offboard_ms": round(self.collect_before_ms, 3),
                "frozen_objects": self.frozen_objects,
                "collections_in_flight": list(self.collections),
                "max_pause_in_flight_ms": round(self.max_pause_ms, 3)}

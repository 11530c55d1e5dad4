"""The control tick: on each deadline of the ``TickSchedule``, the newest pose and measurements
through the pipeline, then (while we command) the flight checks and one setpoint.

The tick runs from the daemon's start: the trackers lock before arming (``tracked`` is set once
the target gate has a track, which ``wait_for_track`` waits for) and the log replays from the
first detection. Setpoints go out only in the ``fly`` phase, between ``begin_flight`` and the
first ``Outcome`` of ``flight_check``, which resolves the ``done`` future the plan waits on.

Each tick kicks the watchdog *before* its work, so a send that hangs stops the next kick. The
telemetry pose is up to one sample old; it is extrapolated to the tick's time with its velocity,
at most ``_MAX_EXTRAPOLATION_S`` (older telemetry means link trouble, which the checks catch).
Every tick writes one line to the flight log (``flightlog.tick_record``).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from onboard import flightlog
from onboard.checks import Limits, Outcome, Vitals, flight_check
from onboard.config import FlightConfig
from onboard.counters import Counters, bounded_append
from onboard.intake import Intake
from onboard.pipeline import TickOutput
from onboard.pipeline_v2 import PipelineV2
from onboard.preflight import Setup
from onboard.schedule import TickSchedule, sleep_until
from onboard.telemetry import TelemetryCache
from onboard.vehicle import OFFBOARD, Vehicle, VehicleError
from onboard.watchdog import Watchdog

log = logging.getLogger("onboard.daemon")  # a part of the daemon: its log lines read as before

_MAX_EXTRAPOLATION_S = 0.1  # older telemetry is not extrapolated further (link trouble)


@dataclass
class Faults:
    """Test hooks (``kfrl-onboard --fault-stall-at-s``): block the event loop to prove the
    watchdog. Never set in a real flight."""

    stall_at_s: float | None = None  # seconds after offboard start
    stall_for_s: float = 1.0


class ControlLoop:
    def __init__(self, cfg: FlightConfig, period_s: float, clock: Callable[[], float],
                 setup: Setup, intake: Intake, telemetry: TelemetryCache, counters: Counters,
                 say: Callable[[str], None], faults: Faults) -> None:
        self.cfg = cfg
        self.period_s = period_s
        self.clock = clock
        self.setup = setup
        self.intake = intake
        self.telemetry = telemetry
        self.counters = counters
        self.flightlog: flightlog.FlightLog | None = None  # opened after the set-up loads
        self._say = say
        self.faults = faults
        self._limits = Limits(cfg.failsafe.link_lost_s, cfg.limits.max_deadline_misses,
                              cfg.limits.max_late_ticks)
        self.tracked = asyncio.Event()
        self.phase = "preflight"
        self.commanding = False
        self.seen_offboard = False
        self.flight_t0_s: float | None = None
        self.gates_passed: list[tuple[int, float]] = []
        self.vehicle: Vehicle | None = None
        self.watchdog: Watchdog | None = None
        self.done: asyncio.Future[Outcome] | None = None
        self._stalled = False

    def begin_flight(self, t0_s: float, vehicle: Vehicle, watchdog: Watchdog,
                     done: asyncio.Future[Outcome]) -> None:
        """From the next tick on: checks and setpoints, the outcome into ``done``."""
        self.flight_t0_s = t0_s
        self.vehicle, self.watchdog, self.done = vehicle, watchdog, done
        self.phase = "fly"
        self.commanding = True

    def resolve(self, outcome: Outcome) -> None:
        """End the plan's wait for the flight with ``outcome`` (the first one counts)."""
        if self.done is not None and not self.done.done():
            self.done.set_result(outcome)

    def end(self, outcome: Outcome) -> None:
        """A check fired: no setpoint from this tick on, and the plan finishes."""
        self.commanding = False
        self.resolve(outcome)

    def hand_over(self) -> None:
        """Operator takeover (F15): the mode is theirs, and our last word to MAVSDK, which
        re-sends it, is a zero velocity, so a switch back to Offboard holds position."""
        self._send_zero("takeover")
        log.warning("operator takeover (mode %s): stopped commanding, not touching the mode",
                    self.telemetry.mode)
        self._say("operator takeover: stopped commanding")

    def on_mode(self, mode: str) -> None:
        """The flight-mode stream's handler: a change is logged; OFFBOARD seen while we
        command arms the takeover check (a flicker between two ticks counts too)."""
        if self.telemetry.on_mode(mode):
            log.info("flight mode %s", mode)
            if self.flightlog is not None:
                self.flightlog.event(self.clock(), "mode", mode=mode)
        if mode == OFFBOARD and self.commanding:
            self.seen_offboard = True

    async def run(self) -> None:
        lim = self.cfg.limits
        schedule = TickSchedule(self.period_s, self.clock(), lim.late_tick_ms, self.counters)
        warm = self.setup.pipeline.warm
        while True:
            slot = schedule.next(self.clock())
            if slot.wait_s > 0.0:
                await sleep_until(slot.deadline_s, slot.wait_s, clock=self.clock,
                                  lead_s=lim.warm_lead_ms / 1e3, warm=warm)
            elif not slot.run:
                continue  # the no-burst rule: wait for the next deadline on the grid
            else:
                await asyncio.sleep(0)
            now = self.clock()
            interval_s = schedule.ticked(slot, now)
            if interval_s is not None and self.phase == "fly":
                bounded_append(self.counters.interval_ms, interval_s * 1e3)
            try:
                self.tick(now)
            except Exception as e:
                if self.phase != "fly":
                    raise  # before the flight: the daemon's internal error, nothing to stop
                self._failed(e)
                return

    def _failed(self, e: Exception) -> None:
        """The tick raised mid-flight (F3, "or raises"): zero velocity at once (else MAVSDK's
        re-send keeps the last command flowing), then the plan's finish holds."""
        log.error("control tick raised %r: zero velocity, then Hold", e, exc_info=e)
        if self.commanding:
            self._send_zero("control error")
        self.end(Outcome.CONTROL_ERROR)

    def _send_zero(self, why: str) -> None:
        """One zero velocity to MAVSDK, which re-sends our last setpoint at 20 Hz until told
        otherwise; a failure is logged, never raised (the caller is already ending the flight)."""
        if self.vehicle is None:
            return
        try:
            self.vehicle.set_velocity_ned_now((0.0, 0.0, 0.0))
        except VehicleError as e:
            log.error("%s: zero setpoint not sent: %s", why, e)

    def tick(self, now: float) -> None:
        latest = self.telemetry.poses.latest()
        if latest is None:
            return
        t_pose, pos, vel, yaw = latest
        # The pipeline wants the drone *now*: telemetry is up to one sample (33 ms) old.
        age_s = min(max(now - t_pose, 0.0), _MAX_EXTRAPOLATION_S)
        pos = pos + vel * age_s
        if self.watchdog is not None and self.commanding:
            self.watchdog.kick()  # the loop is alive; a send that hangs stops the next kick
        self._maybe_stall(now)
        t0 = time.perf_counter_ns()
        meas = self.intake.take()
        pipeline = self.setup.pipeline
        # Only the target's tracker before the setpoint; the other gates' after the send.
        out = pipeline.tick(now, pos, vel, meas, defer=True, drone_yaw_rad=yaw)
        self.counters.ticks += 1
        if out.coasting:
            self.counters.coasting_ticks += 1
        if pipeline.target < len(self.setup.course.gates) and pipeline.has_track(pipeline.target):
            self.tracked.set()
        sent = False
        if self.phase == "fly":
            for k in out.passed:
                t_rel = now - (self.flight_t0_s or now)
                self.gates_passed.append((k, t_rel))
                self._say(f"gate {k + 1} passed at t={t_rel:.2f} s")
            if self.commanding:
                sent = self._check_and_send(now, out)
        t_end = time.perf_counter_ns()
        pipeline.settle()  # completes out.codes and out.gate_est_m for the log
        bounded_append(self.counters.tick_us, (t_end - t0) / 1e3)
        assert self.flightlog is not None
        self.flightlog.write(flightlog.tick_record(now, self.phase, self.telemetry.mode, pos, vel,
                                                   meas, out, sent, (t_end - t0) / 1e3, yaw))

    def _check_and_send(self, now: float, out: TickOutput) -> bool:
        """The flight checks, then the setpoint: whether it was sent."""
        tm, c = self.telemetry, self.counters
        self.seen_offboard = self.seen_offboard or tm.mode == OFFBOARD
        vitals = Vitals(now, self.flight_t0_s, tm.mode, self.seen_offboard,
                        self.watchdog is not None and self.watchdog.tripped,
                        tm.last_telemetry_s, tm.connected, c.miss_streak, c.late_streak,
                        tm.last_heartbeat_s)
        outcome = flight_check(vitals, self._limits, out.done, out.hold, out.reason)
        if outcome is not None:
            self.end(outcome)
            return False
        assert self.vehicle is not None
        sent = False
        t1 = time.perf_counter_ns()
        try:
            self.vehicle.set_velocity_ned_now(out.velocity_m_s, out.yaw_deg)
            self.vehicle.hold_yaw_deg = out.yaw_deg  # v1: always 0
            sent = True
            c.setpoints += 1
        except VehicleError as e:
            log.error("setpoint not sent: %s", e)
        bounded_append(c.send_us, (time.perf_counter_ns() - t1) / 1e3)
        return sent

    def on_vehicle_params(self, found: dict[str, float | int]) -> None:
        """Contract v2: the yaw rule's rate limit becomes min(90 deg/s, the vehicle's
        ``MPC_YAWRAUTO_MAX``), logged as a ``yaw_rate`` event (replay reads it)."""
        pipeline = self.setup.pipeline
        if not isinstance(pipeline, PipelineV2):
            return
        found_deg = found.get("MPC_YAWRAUTO_MAX")
        rate = pipeline.set_yaw_rate_limit(None if found_deg is None else float(found_deg))
        if self.flightlog is not None:
            self.flightlog.event(self.clock(), "yaw_rate", yaw_rate_max_rad_s=rate,
                                 vehicle_deg_s=found_deg)

    def hold_yaw_deg(self) -> float:
        """The yaw a zero-velocity setpoint carries before the first tick's: contract v1 0 (north,
        as always); v2 the vehicle's yaw now, so entering offboard does not turn it."""
        latest = self.telemetry.poses.latest()
        if not isinstance(self.setup.pipeline, PipelineV2) or latest is None \
                or not math.isfinite(latest[3]):
            return 0.0
        return math.degrees(latest[3])

    def _maybe_stall(self, now: float) -> None:
        f = self.faults
        if (f.stall_at_s is None or self._stalled or self.phase != "fly"
                or self.flight_t0_s is None or now - self.flight_t0_s < f.stall_at_s):
            return
        self._stalled = True
        log.warning("fault injection: blocking the event loop for %.2f s", f.stall_for_s)
        if self.flightlog is not None:
            self.flightlog.event(now, "fault_stall", seconds=f.stall_for_s)
        time.sleep(f.stall_for_s)  # deliberately blocks the loop: what the watchdog must catch

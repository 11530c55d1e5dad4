"""The flight daemon: the only module that creates tasks, timeouts and the event loop.

Flight plan (``Daemon._fly``), each step a named coroutine whose bound the caller owns
(``_bounded``: ``asyncio.timeout(cfg.timeouts.x_s)``, a timeout is a ``FlightAbort``):

    connect -> wait_ready (position + home) -> check_params -> wait_for_track (F7) -> arm
    -> take_off -> start_offboard (a fresh setpoint, bounded retries) -> fly (control loop)
    -> finish (Hold or Land, by config)

The parts it orchestrates, each testable on its own:

    onboard.preflight  load_setup: course, parameters, model, pipeline (what --check checks)
    onboard.telemetry  TelemetryCache: the streams' samples, one synchronous on_* call each
    onboard.intake     Intake: camera datagrams / frames -> Measurements (newest per gate)
    onboard.control    ControlLoop: each tick's pipeline, flight checks and setpoint
    onboard.schedule   TickSchedule: the tick's deadline grid, skip-ahead and no-burst rules
    onboard.checks     flight_check: the per-tick failsafes, an Outcome
    onboard.realtime   RealtimePriority: SCHED_FIFO for the run (limits.realtime_priority)
    onboard.gcpause    FlightGc: no full garbage collection mid-flight
    onboard.watchdog   Watchdog: zero velocity and Hold from its own thread (F3)
    onboard.counters   Counters and summary.json

Tasks (one ``asyncio.TaskGroup``): the plan, one per telemetry stream, the camera intake and
the control loop (which ticks from the start, so trackers lock before arming, and commands only
in the ``fly`` phase). Whatever happens, the ``finally`` leaves the vehicle in Hold (or Land on
a signal if configured) and closes the log. Exit codes: ``onboard.preflight``, ``EXIT_*`` here.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import signal
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path
from typing import Any, TypeVar

from onboard import contract, counters, flightlog, params
from onboard.checks import Outcome
from onboard.config import FlightConfig, TimeoutsConfig
from onboard.control import ControlLoop, Faults
from onboard.counters import Counters
from onboard.gcpause import FlightGc
from onboard.intake import Intake
from onboard.preflight import (
    EXIT_ARM,
    EXIT_CONFIG,
    EXIT_CONNECT,
    EXIT_FAILSAFE,
    EXIT_INTERNAL,
    EXIT_NO_TRACK,
    EXIT_NOT_READY,
    EXIT_OFFBOARD,
    EXIT_OK,
    EXIT_PARAMS,
    EXIT_TAKEOFF,
    EXIT_TAKEOVER,
    FlightAbort,
    Setup,
    check,
    load_setup,
    log_header,
    refuse_differences,
)
from onboard.realtime import RealtimePriority, realtime_refusal
from onboard.telemetry import TelemetryCache
from onboard.vehicle import HOLD, LAND, OFFBOARD, Vehicle, VehicleError
from onboard.watchdog import Watchdog

log = logging.getLogger(__name__)

__all__ = ["EXIT_ARM", "EXIT_CONFIG", "EXIT_CONNECT", "EXIT_FAILSAFE", "EXIT_INTERNAL", "EXIT_NOT_READY",
           "EXIT_NO_TRACK", "EXIT_OFFBOARD", "EXIT_OK", "EXIT_PARAMS", "EXIT_TAKEOFF", "EXIT_TAKEOVER",
           "Counters", "Daemon", "Faults", "FlightAbort", "Outcome", "Setup", "check", "check_vehicle",
           "load_setup", "realtime_refusal", "run"]

T = TypeVar("T")


async def _bounded(step: Awaitable[T], timeout_s: float, code: int, reason: str) -> T:
    """One plan step under its bound: past ``timeout_s`` the flight aborts with ``code``."""
    try:
        async with asyncio.timeout(timeout_s):
            return await step
    except TimeoutError:
        raise FlightAbort(code, reason) from None


class Daemon:
    def __init__(
        self,
        cfg: FlightConfig,
        *,
        force: bool = False,
        clock: Callable[[], float] = time.monotonic,
        log_dir: Path | None = None,
        faults: Faults | None = None,
        progress: Callable[[str], None] | None = None,
        control_period_s: float | None = None,
    ) -> None:
        """``control_period_s``: a benchmark hook (no config field, no CLI option), e.g. 0.02 s for the
        50 Hz load benchmark; the watchdog limit follows it. Only for a policy whose action does not
        depend on the period (the pursuit test policy): a trained policy is pinned to ``DT_S``."""
        self.cfg = cfg
        if control_period_s is not None and not 0.005 <= control_period_s <= 1.0:
            raise ValueError(f"control_period_s: must be in [0.005, 1.0], got {control_period_s}")
        self.period_s = contract.DT_S if control_period_s is None else float(control_period_s)
        self.force = force
        self.clock = clock
        self.faults = faults or Faults()
        self._progress = progress or (lambda msg: log.info("%s", msg))
        self.log_dir = log_dir or cfg.log_dir / time.strftime("%Y%m%d-%H%M%S")
        self.counters = Counters()
        self.telemetry = TelemetryCache(clock)
        self.signalled: str | None = None
        self.exit_reason = ""
        self._plan_task: asyncio.Task[int] | None = None
        self._streams: list[asyncio.Task[Any]] = []
        self.realtime = RealtimePriority(cfg.limits.realtime_priority)
        # The detection worker stays at normal priority even when the loop is real-time: a
        # flood of frames must not take a core away from everything else.
        self.executor = concurrent.futures.ThreadPoolExecutor(
            1, thread_name_prefix="kfrl-detect", initializer=self.realtime.normal_priority)
        self.setup: Setup | None = None
        self.intake: Intake | None = None
        self.control: ControlLoop | None = None
        self.vehicle: Vehicle | None = None
        self.flightlog: flightlog.FlightLog | None = None
        self.watchdog: Watchdog | None = None
        self.gc = FlightGc()

    @property
    def realtime_priority(self) -> int:
        """The SCHED_FIFO priority applied (0: normal scheduling)."""
        return self.realtime.applied

    @property
    def phase(self) -> str:
        return self.control.phase if self.control is not None else "preflight"

    @property
    def gates_passed(self) -> list[tuple[int, float]]:
        return self.control.gates_passed if self.control is not None else []

    @property
    def flight_t0_s(self) -> float | None:
        return self.control.flight_t0_s if self.control is not None else None

    def load(self) -> Setup:
        """``preflight.load_setup`` and the parts built on it (FlightAbort: EXIT_CONFIG)."""
        self.setup = s = load_setup(self.cfg)
        self.intake = Intake(self.cfg.camera, s.course, s.detector, self.telemetry,
                             self.counters, self.executor, self.clock)
        self.control = ControlLoop(self.cfg, self.period_s, self.clock, s, self.intake,
                                   self.telemetry, self.counters, self._say, self.faults)
        return s

    def _say(self, msg: str) -> None:
        self._progress(msg)
        if self.flightlog is not None:
            self.flightlog.event(self.clock(), "progress", msg=msg)

    # ---------------------------------------------------------------------------------------
    async def run(self) -> int:
        try:
            setup = self.load()
        except FlightAbort as e:
            log.error("%s", e.reason)
            self.exit_reason = e.reason
            return e.code
        assert self.control is not None
        fl = self.flightlog = self.control.flightlog = flightlog.FlightLog(
            self.log_dir, log_header(self.cfg, setup))
        _signal_handlers(self._on_signal)
        code = EXIT_INTERNAL
        try:
            with self.realtime as rt:
                if rt.requested:
                    fl.event(self.clock(), "realtime", requested=rt.requested, applied=rt.applied,
                             reason=rt.reason)
                try:
                    async with asyncio.TaskGroup() as tg:
                        self._tg = tg
                        self._plan_task = tg.create_task(self._plan(), name="plan")
                    code = self._plan_task.result()
                except* Exception as eg:
                    log.error("daemon failed: %s", eg.exceptions[0], exc_info=eg.exceptions[0])
                    self.exit_reason = f"internal error: {eg.exceptions[0]!r}"
                    code = EXIT_INTERNAL
                finally:
                    self._release()
        finally:  # outside the real-time class: closing writes the ULog (seconds after a long flight)
            fl.close(self.summary(code))
        return code

    def _release(self) -> None:
        _signal_handlers(None)
        if self.watchdog is not None:
            self.watchdog.stop()
        if self.vehicle is not None:
            self.vehicle.close()
        self.executor.shutdown(wait=False, cancel_futures=True)
        self.gc.end()

    def _on_signal(self, name: str) -> None:
        log.warning("%s received", name)
        if self.signalled is not None:
            return
        self.signalled = name
        if self.control is not None and self.control.phase == "fly":
            self.control.resolve(Outcome.SIGNAL)
        elif self._plan_task is not None:
            self._plan_task.cancel()

    async def _plan(self) -> int:
        code = EXIT_INTERNAL
        try:
            code = await self._fly()
        except FlightAbort as e:
            log.error("flight aborted: %s", e.reason)
            self.exit_reason = e.reason
            code = e.code
        except asyncio.CancelledError:
            if self.signalled is None:
                raise
            current = asyncio.current_task()
            if current is not None:
                current.uncancel()
            self.exit_reason = f"stopped by {self.signalled}"
            code = EXIT_OK
        except Exception as e:
            log.exception("plan failed")
            self.exit_reason = f"internal error: {e!r}"
            code = EXIT_INTERNAL
        finally:
            assert self.control is not None
            self.control.commanding = False
            try:
                if self.vehicle is not None and self.exit_reason != Outcome.TAKEOVER:
                    await _safe_state(self.vehicle, self.telemetry, self.cfg.timeouts.mode_s,
                                      self._say)
            finally:
                for t in self._streams:
                    t.cancel()
        return code

    # ---------------------------------------------------------------------------------------
    # the flight plan
    async def _fly(self) -> int:
        t, link = self.cfg.timeouts, self.cfg.link
        self.vehicle = Vehicle(link.url, link.autopilot_sysid)
        await _bounded(self.connect(), t.connect_s, EXIT_CONNECT,
                       f"no autopilot sysid {link.autopilot_sysid} on {link.url} within "
                       f"{t.connect_s} s")
        self._start_streams()
        await _bounded(self.wait_ready(), t.ready_s, EXIT_NOT_READY,
                       f"no position/home within {t.ready_s} s")
        await _bounded(self.check_params(), t.params_s, EXIT_PARAMS,
                       f"parameters not read within {t.params_s} s")
        await _bounded(self.wait_for_track(), t.track_wait_s, EXIT_NO_TRACK,
                       f"no track of gate 1 within {t.track_wait_s} s: not arming")
        await _bounded(self.arm(), t.arm_s, EXIT_ARM, f"not armed within {t.arm_s} s")
        await _bounded(self.take_off(), t.takeoff_s, EXIT_TAKEOFF,
                       f"take-off not done within {t.takeoff_s} s")
        done = await self.start_offboard()
        try:
            async with asyncio.timeout(t.flight_s):
                outcome = await done  # the control loop's flight checks decide
        except TimeoutError:
            outcome = Outcome.FLIGHT_TIMEOUT
        return await self.finish(outcome)

    async def connect(self) -> None:
        assert self.vehicle is not None
        try:
            await self.vehicle.connect()
        except VehicleError as e:
            raise FlightAbort(EXIT_CONNECT, str(e)) from None
        self._say("connected")

    def _start_streams(self) -> None:
        v, tm = self.vehicle, self.telemetry
        assert v is not None and self.intake is not None and self.control is not None
        tasks = {"positions": _feed(v.positions(), tm.on_position),
                 "attitude": _feed(v.attitudes(), tm.on_attitude),
                 "modes": _feed(v.flight_modes(), self.control.on_mode),
                 "armed": _feed(v.armed_states(), tm.on_armed),
                 "home": _feed(v.home_positions(), lambda _home: tm.on_home()),
                 "odometry": _feed(v.odometry_stamps(), tm.on_odometry),
                 "connection": _feed(v.connection_states(), tm.on_connection),
                 "camera": self.intake.run(), "control": self.control.run()}
        self._streams = [self._tg.create_task(c, name=n) for n, c in tasks.items()]

    async def wait_ready(self) -> None:
        await self.telemetry.position_seen.wait()
        await self.telemetry.home.wait()
        self._say("ready (position and home)")

    async def check_params(self) -> None:
        assert self.vehicle is not None and self.setup is not None and self.control is not None
        diffs = params.compare(self.setup.expected_params, found := await self.vehicle.all_params())
        if self.flightlog is not None:
            self.flightlog.event(self.clock(), "params", differences=[str(d) for d in diffs])
        refuse_differences(diffs, self.cfg, self.force)
        self.control.on_vehicle_params(found)  # v2: the yaw rule's rate limit
        self._say("parameters ok" if not diffs else "parameters differ (forced)")

    async def wait_for_track(self) -> None:
        assert self.control is not None
        await self.control.tracked.wait()
        self._say("gate 1 tracked")

    async def arm(self) -> None:
        assert self.vehicle is not None
        try:
            await self.vehicle.arm()
        except VehicleError as e:
            raise FlightAbort(EXIT_ARM, f"arming refused: {e}") from None
        while not self.telemetry.armed:
            await self.telemetry.wait_change()
        self._say("armed")

    async def take_off(self) -> None:
        assert self.vehicle is not None
        alt = self.cfg.plan.takeoff_alt_m
        try:
            await self.vehicle.takeoff(alt)
        except VehicleError as e:
            raise FlightAbort(EXIT_TAKEOFF, f"take-off refused: {e}") from None
        while (h := self.telemetry.altitude_m()) is None or h < alt - 0.3:
            await self.telemetry.wait_change()
        self._say(f"at take-off altitude {alt:.1f} m")

    async def start_offboard(self) -> asyncio.Future[Outcome]:
        """Offboard on, the watchdog armed, the control loop commanding: returns the future
        its flight checks resolve with the flight's outcome."""
        v, c, fl = self.vehicle, self.control, self.flightlog
        assert v is not None and c is not None and fl is not None
        # No full collection mid-flight (onboard.gcpause): the vehicle hovers under PX4's own
        # control here, so this is the moment the one collection may take its time.
        self.gc.begin()
        v.hold_yaw_deg = c.hold_yaw_deg()
        await _start_offboard(v, self.cfg.plan.offboard_retries, self.cfg.timeouts.offboard_s)
        c.setup.pipeline.begin_flight()
        fl.event(self.clock(), "begin_flight")
        done: asyncio.Future[Outcome] = asyncio.get_running_loop().create_future()
        t0_s = self.clock()
        limit_s = self.cfg.failsafe.watchdog_periods * self.period_s
        self.watchdog = Watchdog(limit_s, v.emergency_zero_and_hold, self.clock).start()
        self.watchdog.arm()
        c.begin_flight(t0_s, v, self.watchdog, done)
        self._say("offboard")
        if self.signalled is not None:
            c.resolve(Outcome.SIGNAL)
        return done

    async def finish(self, outcome: Outcome) -> int:
        """Leave offboard according to ``outcome``; returns the exit code."""
        assert self.control is not None and self.vehicle is not None
        self.control.commanding = False
        self.control.phase = "finish"
        if self.watchdog is not None:
            self.watchdog.disarm()
        self.exit_reason = outcome.value
        assert self.flightlog is not None
        self.flightlog.event(self.clock(), "finish", outcome=outcome.value)
        if outcome is Outcome.TAKEOVER:
            self.control.hand_over()  # the mode is the operator's; our last word is zero
            return EXIT_TAKEOVER
        plan = self.cfg.plan
        action = {Outcome.DONE: plan.after_last_gate, Outcome.SIGNAL: plan.on_signal}.get(
            outcome, "hold")
        await _leave_offboard(self.vehicle, self.telemetry, action, self.cfg.timeouts, self._say)
        if outcome in (Outcome.DONE, Outcome.SIGNAL):
            return EXIT_OK
        log.error("flight ended by failsafe: %s (vehicle mode %s)", outcome.value,
                  self.telemetry.mode)
        self._say(f"failsafe: {outcome.value}")
        return EXIT_FAILSAFE

    def summary(self, code: int) -> dict[str, Any]:
        s = self.setup
        return counters.summary(
            code, self.counters, exit_reason=self.exit_reason, gates_passed=self.gates_passed,
            n_gates=len(s.course.gates) if s is not None else None,
            realtime_priority=self.realtime_priority, px4_boot=self.telemetry.px4_boot(),
            nonfinite_actions=s.pipeline.safety.nonfinite_total if s is not None else 0,
            watchdog=self.watchdog, gc=self.gc.summary(), flightlog=self.flightlog)


def _signal_handlers(handler: Callable[[str], None] | None) -> None:
    """SIGINT and SIGTERM to ``handler(name)`` on the running loop, or back (None)."""
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            if handler is None:
                loop.remove_signal_handler(sig)
            else:
                loop.add_signal_handler(sig, handler, sig.name)


async def _start_offboard(v: Vehicle, retries: int, offboard_s: float) -> None:
    last: Exception | None = None
    for attempt in range(1, retries + 1):
        try:
            async with asyncio.timeout(offboard_s):
                # A fresh setpoint before every start(): MAVSDK refuses start() without one,
                # and after a rejected switch it may have stopped re-sending.
                await v.set_velocity_ned((0.0, 0.0, 0.0))
                await v.start_offboard()
            return
        except (VehicleError, TimeoutError) as e:
            last = e
            log.warning("offboard start attempt %d failed: %r", attempt, e)
            await asyncio.sleep(0.2)
    raise FlightAbort(EXIT_OFFBOARD, f"offboard refused after {retries} attempts: {last!r}")


async def _leave_offboard(v: Vehicle, tm: TelemetryCache, action: str,
                          timeouts: TimeoutsConfig, say: Callable[[str], None]) -> None:
    """Zero velocity, then Land or Hold (offboard stop), confirmed by the mode; after Land,
    until disarmed."""
    want = LAND if action == "land" else HOLD
    try:
        async with asyncio.timeout(timeouts.mode_s):
            with contextlib.suppress(VehicleError):
                await v.set_velocity_ned((0.0, 0.0, 0.0))
            if want == LAND:
                await v.land()
            else:
                await v.stop_offboard()
            while tm.mode != want:
                await tm.wait_change()
    except (TimeoutError, VehicleError) as e:
        log.error("could not confirm %s: %r", want, e)
        return
    say(want.lower())
    if want == LAND:
        try:
            async with asyncio.timeout(timeouts.takeoff_s):
                while tm.armed:
                    await tm.wait_change()
            say("landed")
        except TimeoutError:
            log.warning("still armed %s s after Land", timeouts.takeoff_s)


async def _safe_state(v: Vehicle, tm: TelemetryCache, mode_s: float,
                      say: Callable[[str], None]) -> None:
    """Hold unless holding, landing, disarmed or never connected (the caller skips a takeover)."""
    if v.offboard is None or not tm.armed or tm.mode in (HOLD, LAND):
        return
    try:
        async with asyncio.timeout(mode_s):
            if tm.mode == OFFBOARD:
                await v.stop_offboard()
            else:
                await v.hold()
            while tm.mode not in (HOLD, LAND):
                await tm.wait_change()
        say("hold")
    except (TimeoutError, VehicleError) as e:
        log.error("safe state: could not confirm Hold: %r", e)


async def _feed(samples: AsyncIterator[T], on_sample: Callable[[T], None]) -> None:
    """A telemetry stream's task: every sample to its ``on_*`` handler."""
    async for x in samples:
        on_sample(x)


async def check_vehicle(cfg: FlightConfig, timeout_s: float) -> tuple[int, str]:
    """``--check`` with a reachable vehicle: compare its parameters, never arm."""
    v = Vehicle(cfg.link.url, cfg.link.autopilot_sysid)
    expected = params.load_params(cfg.params_file)
    try:
        async with asyncio.timeout(timeout_s):
            await v.connect()
        async with asyncio.timeout(cfg.timeouts.params_s):
            found = await v.all_params()
    except (TimeoutError, VehicleError) as e:
        return EXIT_CONNECT, f"vehicle not checked: {e!r}"
    finally:
        v.close()
    diffs = params.compare(expected, found)
    if diffs:
        return EXIT_PARAMS, "parameters differ: " + "; ".join(str(x) for x in diffs)
    return EXIT_OK, f"vehicle parameters match ({len(expected)} checked)"


def run(cfg: FlightConfig, **kw: Any) -> tuple[int, Daemon]:
    d = Daemon(cfg, **kw)
    code = asyncio.run(d.run())
    return code, d

"""The flight daemon: the only module that creates tasks, timeouts and the event loop.

Flight plan, each step a named coroutine whose bound the caller owns
(``async with asyncio.timeout(cfg.timeouts.x_s)``):

    connect -> wait_ready (position + home) -> check_params -> wait_for_track (F7) -> arm
    -> take_off -> prime_setpoint -> start_offboard (bounded retries) -> fly (control loop)
    -> finish (Hold or Land, by config)

Tasks (one ``asyncio.TaskGroup``): the plan, one per telemetry stream (position/velocity, attitude,
flight mode, armed, home), the camera receiver + detector, and the control tick at 1/DT_S Hz on
absolute deadlines. The control tick runs from the start (so trackers lock before arming and the
log replays from the first detection) but sends setpoints only during the ``fly`` phase. The
watchdog (``onboard.watchdog``) runs in its own thread. With ``limits.realtime_priority`` the
event loop's thread runs under SCHED_FIFO for the run (restored after). Before offboard one full
garbage collection runs and the heap is frozen, so none falls due mid-flight (``onboard.gcpause``).
Whatever happens, the ``finally`` leaves the vehicle in Hold (or Land on a signal if configured)
and closes the log.

Exit codes (``kfrl-onboard``):

    0  flight completed, or stopped by SIGINT/SIGTERM (vehicle in Hold/Land)
    1  internal error (vehicle left in Hold)
    2  configuration, course, parameter file or model refused (F8, F9, or a non-finite action on
       the model's load-time self-test: F10)
    3  no autopilot with the configured system id on the link
    4  vehicle not ready (no position / home) in time
    5  vehicle parameters differ from firmware_params (F12); --force overrides
    6  no gate track within timeouts.track_wait_s: never armed (F7)
    7  arming refused (F14)
    8  take-off failed
    9  offboard refused after the retries (F13)
    10 flight ended by a failsafe (safety hold, watchdog, link loss, deadline misses)
    11 operator takeover (F15): we stopped commanding and did not touch the mode
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
import math
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from onboard import contract, flightlog, params
from onboard.config import FlightConfig
from onboard.course import Course, CourseError, load_course
from onboard.gcpause import FlightGc
from onboard.detection import GateDetector, camera_to_world
from onboard.pipeline import Measurement, Pipeline, PoseHistory, TickOutput, tracker_for_policy
from onboard.policy import OnnxPolicy, PolicyError
from onboard.safety import Safety, SafetyConfig
from onboard.vehicle import HOLD, LAND, OFFBOARD, Vehicle, VehicleError
from onboard.watchdog import Watchdog
from onboard.wire import WireError, decode_jpeg, parse_detection_datagram, parse_frame_datagram

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_CONFIG = 2
EXIT_CONNECT = 3
EXIT_NOT_READY = 4
EXIT_PARAMS = 5
EXIT_NO_TRACK = 6
EXIT_ARM = 7
EXIT_TAKEOFF = 8
EXIT_OFFBOARD = 9
EXIT_FAILSAFE = 10
EXIT_TAKEOVER = 11

# Heartbeats come at 1 Hz (plus one on each change): OFFBOARD must show up within this.
_OFFBOARD_CONFIRM_S = 3.0
_MAX_EXTRAPOLATION_S = 0.1  # older telemetry is not extrapolated further (link trouble)


class FlightAbort(Exception):
    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


@dataclass
class Faults:
    """Test hooks (``kfrl-onboard --fault-stall-at-s``): block the event loop to prove the
    watchdog. Never set in a real flight."""

    stall_at_s: float | None = None  # seconds after offboard start
    stall_for_s: float = 1.0


@dataclass
class Counters:
    frames: int = 0
    bad_datagrams: int = 0
    datagrams_received: int = 0
    datagrams_superseded: int = 0  # replaced by a newer one before it was parsed
    # Still waiting, or mid-parse, when the camera stopped (the flight ended): with it,
    # datagrams_received == frames + bad_datagrams + datagrams_superseded + this, always.
    datagrams_unparsed: int = 0
    bad_by_reason: dict[str, int] = field(default_factory=dict)  # WireError.reason: a fixed set
    detections: int = 0
    detections_nonfinite: int = 0  # a good datagram whose gate maps to a non-finite world point
    ticks: int = 0
    deadline_misses: int = 0
    miss_streak: int = 0
    late_ticks: int = 0  # woke more than limits.late_tick_ms after the deadline (F11)
    late_streak: int = 0
    coasting_ticks: int = 0
    setpoints: int = 0
    detect_us: list[float] = field(default_factory=list)
    tick_us: list[float] = field(default_factory=list)
    send_us: list[float] = field(default_factory=list)
    interval_ms: list[float] = field(default_factory=list)
    late_ms: list[float] = field(default_factory=list)  # wake-up after the deadline


def _bounded_append(lst: list[float], v: float, limit: int = 200_000) -> None:
    if len(lst) < limit:
        lst.append(v)


class _LatestDatagram(asyncio.DatagramProtocol):
    """Keeps only the newest datagram (a stale frame is worth nothing: no growing queue)."""

    def __init__(self, clock: Callable[[], float], counters: Counters | None = None) -> None:
        self.latest: tuple[bytes, float] | None = None
        self.event = asyncio.Event()
        self.received = 0
        self._clock = clock
        self._counters = counters if counters is not None else Counters()

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.received += 1
        self._counters.datagrams_received += 1
        if self.latest is not None:
            self._counters.datagrams_superseded += 1  # a flood cannot queue up: counted, gone
        self.latest = (data, self._clock())
        self.event.set()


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
        """``control_period_s``: a benchmark hook (no config field, no CLI option) to tick at
        another period than the contract's ``DT_S``, e.g. 0.02 s for the 50 Hz load benchmark.
        Only meaningful for a policy whose action does not depend on the period (the pursuit
        test policy: fly at the predicted gate); a trained policy flies at the ``dt_s`` it was
        trained at, which its contract pins to ``DT_S``. The watchdog limit follows the period."""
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
        self.poses = PoseHistory()
        self.yaw_rad = 0.0
        self.roll_rad = 0.0
        self.pitch_rad = 0.0
        self.mode: str | None = None
        self.armed = False
        self.home_seen = False
        self.last_telemetry_s = -math.inf
        self.connected = True
        self.pending: dict[int, Measurement] = {}
        self.phase = "preflight"
        self.commanding = False
        self.seen_offboard = False
        self.signalled: str | None = None
        self.flight_t0_s: float | None = None
        self.gates_passed: list[tuple[int, float]] = []
        self.exit_reason = ""
        self._stalled = False
        self._events: dict[str, asyncio.Event] = {}
        self._flight_done: asyncio.Future[str] | None = None
        self._plan_task: asyncio.Task[int] | None = None
        self._streams: list[asyncio.Task[Any]] = []
        self.realtime_priority = 0  # the SCHED_FIFO priority applied (0: normal scheduling)
        self._sched_before: tuple[int, Any] | None = None
        # The detection worker stays at normal priority even when the loop is real-time: a
        # flood of frames must not take a core away from everything else.
        self._executor = concurrent.futures.ThreadPoolExecutor(
            1, thread_name_prefix="kfrl-detect", initializer=self._normal_priority)
        self.vehicle: Vehicle | None = None
        self.flightlog: flightlog.FlightLog | None = None
        self.watchdog: Watchdog | None = None
        self.gc = FlightGc()

    # ---------------------------------------------------------------------------------------
    # set-up that needs no vehicle (also what --check validates)
    def load(self) -> None:
        cfg = self.cfg
        try:
            self.course: Course = load_course(cfg.course_file)
        except CourseError as e:
            raise FlightAbort(EXIT_CONFIG, f"course: {e}") from None
        try:
            self.expected_params = params.load_params(cfg.params_file)
        except params.ParamsError as e:
            raise FlightAbort(EXIT_CONFIG, f"parameters: {e}") from None
        try:
            self.policy = OnnxPolicy(cfg.resolved_model_path())
        except (PolicyError, contract.ContractError) as e:
            raise FlightAbort(EXIT_CONFIG, f"model: {e}") from None
        if cfg.limits.v_max_m_s != contract.V_MAX_M_S:
            raise FlightAbort(EXIT_CONFIG, f"limits.v_max_m_s: {cfg.limits.v_max_m_s} differs from "
                              f"the contract's V_MAX_M_S {contract.V_MAX_M_S}")
        self.limits = params.velocity_limits(self.expected_params)
        f = cfg.failsafe
        self.safety_cfg = SafetyConfig.from_box(
            self.course.world, self.limits, cfg.limits.v_max_m_s,
            geofence_margin_m=cfg.limits.geofence_margin_m,
            brake_accel_m_s2=cfg.limits.brake_accel_m_s2,
            max_nonfinite=cfg.limits.max_nonfinite_actions,
            coast_s=f.coast_s, lost_zero_s=f.lost_zero_s,
        )
        # The estimator the policy was trained with, from the model's metadata.
        self.tracker = tracker_for_policy(self.policy, self.policy.scenario, self.course)
        self.tracker_cfg = self.tracker.cfg
        self.pipeline = Pipeline(self.course, self.policy.scenario, self.policy,
                                 Safety(self.safety_cfg), self.tracker_cfg, cfg.limits.v_max_m_s,
                                 cfg.plan.stop_after_gate_s, tracker_kind=self.tracker.kind,
                                 ekf_cfg=self.tracker.ekf_cfg)
        if cfg.camera.source == "udp-frames" or cfg.camera.source == "opencv":
            import cv2

            # One OpenCV thread: its worker threads competed with the control loop's pre-deadline
            # spin for the two cores (image-path p50 1.5-1.8x worse with the default two).
            cv2.setNumThreads(1)
            self.detector: GateDetector | None = GateDetector(self.course)
        else:
            self.detector = None

    def _open_log(self) -> None:
        header = flightlog.header_for(
            self.course.source if self.cfg.course_file is not None else None,
            str(self.policy.path), self.policy.sha256, self.policy.scenario.name,
            self.safety_cfg, self.tracker_cfg, self.cfg.limits.v_max_m_s,
            [g.x_m for g in self.course.gates],
            {"config": self.cfg.source, "camera_source": self.cfg.camera.source,
             "fly_through_s": self.cfg.plan.stop_after_gate_s,
             "tracker_kind": self.tracker.kind,
             "ekf": None if self.tracker.ekf_cfg is None else asdict(self.tracker.ekf_cfg),
             "contract": contract.metadata(self.policy.scenario)},
        )
        self.flightlog = flightlog.FlightLog(self.log_dir, header)

    def _event(self, name: str) -> asyncio.Event:
        return self._events.setdefault(name, asyncio.Event())

    def _say(self, msg: str) -> None:
        self._progress(msg)
        if self.flightlog is not None:
            self.flightlog.event(self.clock(), "progress", msg=msg)

    # ---------------------------------------------------------------------------------------
    async def run(self) -> int:
        try:
            self.load()
        except FlightAbort as e:
            log.error("%s", e.reason)
            self.exit_reason = e.reason
            return e.code
        self._open_log()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, self._on_signal, sig.name)
        code = EXIT_INTERNAL
        self._enter_realtime()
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
            for sig in (signal.SIGINT, signal.SIGTERM):
                with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                    loop.remove_signal_handler(sig)
            if self.watchdog is not None:
                self.watchdog.stop()
            if self.vehicle is not None:
                self.vehicle.close()
            self._executor.shutdown(wait=False, cancel_futures=True)
            self.gc.end()
            assert self.flightlog is not None
            self.flightlog.close(self.summary(code))
            self._leave_realtime()
        return code

    # ---------------------------------------------------------------------------------------
    # real-time priority (limits.realtime_priority)
    def _enter_realtime(self) -> None:
        """SCHED_FIFO for the calling thread (the event loop's: tick, telemetry, camera).
        Refused (no root, no CAP_SYS_NICE, not Linux) -> one warning, normal priority: the
        flight is no less safe for it, its ticks are only easier to delay (F11's late-tick
        Hold still applies). The loop never spins unbounded: ``_sleep_until`` spins at most
        2 x ``warm_lead_ms`` per tick, the rest of each period it sleeps."""
        prio = self.cfg.limits.realtime_priority
        if prio == 0:
            return
        before, why = _set_fifo(prio)
        if before is not None:
            self._sched_before = before
            self.realtime_priority = prio
            log.info("control loop thread at SCHED_FIFO priority %d", prio)
        if why:
            log.warning("limits.realtime_priority = %d not applied: %s; the control loop runs "
                        "at normal priority", prio, why)
        if self.flightlog is not None:
            self.flightlog.event(self.clock(), "realtime", requested=prio,
                                 applied=self.realtime_priority, reason=why)

    def _leave_realtime(self) -> None:
        """Back to the scheduling the thread had (``daemon.run`` may be called in-process)."""
        if self._sched_before is None:
            return
        policy, param = self._sched_before
        self._sched_before = None
        try:
            os.sched_setscheduler(0, policy, param)
        except OSError as e:
            log.warning("could not restore the thread's scheduling policy: %s", e)

    def _normal_priority(self) -> None:
        """Executor-thread initializer: leave the real-time class the loop thread passed on."""
        if self._sched_before is None:
            return
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))

    def _on_signal(self, name: str) -> None:
        log.warning("%s received", name)
        if self.signalled is not None:
            return
        self.signalled = name
        if self.phase == "fly" and self._flight_done is not None:
            if not self._flight_done.done():
                self._flight_done.set_result("signal")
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
            self.commanding = False
            try:
                await self._safe_state()
            finally:
                for t in self._streams:
                    t.cancel()
        return code

    # ---------------------------------------------------------------------------------------
    # plan steps
    async def _fly(self) -> int:
        t = self.cfg.timeouts
        self.vehicle = Vehicle(self.cfg.link.url, self.cfg.link.autopilot_sysid)
        try:
            async with asyncio.timeout(t.connect_s):
                await self.connect()
        except TimeoutError:
            raise FlightAbort(EXIT_CONNECT, f"no autopilot sysid {self.cfg.link.autopilot_sysid} "
                              f"on {self.cfg.link.url} within {t.connect_s} s") from None
        self._start_streams()
        try:
            async with asyncio.timeout(t.ready_s):
                await self.wait_ready()
        except TimeoutError:
            raise FlightAbort(EXIT_NOT_READY, f"no position/home within {t.ready_s} s") from None
        try:
            async with asyncio.timeout(t.params_s):
                await self.check_params()
        except TimeoutError:
            raise FlightAbort(EXIT_PARAMS, f"parameters not read within {t.params_s} s") from None
        try:
            async with asyncio.timeout(t.track_wait_s):
                await self.wait_for_track()
        except TimeoutError:
            raise FlightAbort(EXIT_NO_TRACK, f"no track of gate 1 within {t.track_wait_s} s: "
                              "not arming") from None
        try:
            async with asyncio.timeout(t.arm_s):
                await self.arm()
        except TimeoutError:
            raise FlightAbort(EXIT_ARM, f"not armed within {t.arm_s} s") from None
        try:
            async with asyncio.timeout(t.takeoff_s):
                await self.take_off()
        except TimeoutError:
            raise FlightAbort(EXIT_TAKEOFF, f"take-off not done within {t.takeoff_s} s") from None
        await self.start_offboard()
        try:
            async with asyncio.timeout(t.flight_s):
                outcome = await self.fly()
        except TimeoutError:
            outcome = "hold:flight_timeout"
        return await self.finish(outcome)

    async def connect(self) -> None:
        assert self.vehicle is not None
        try:
            await self.vehicle.connect()
        except VehicleError as e:
            raise FlightAbort(EXIT_CONNECT, str(e)) from None
        self._say("connected")

    def _start_streams(self) -> None:
        tg = self._tg
        self._streams = [
            tg.create_task(self._stream_positions(), name="positions"),
            tg.create_task(self._stream_attitude(), name="attitude"),
            tg.create_task(self._stream_modes(), name="modes"),
            tg.create_task(self._stream_armed(), name="armed"),
            tg.create_task(self._stream_home(), name="home"),
            tg.create_task(self._stream_connection(), name="connection"),
            tg.create_task(self._camera(), name="camera"),
            tg.create_task(self._control_loop(), name="control"),
        ]

    async def wait_ready(self) -> None:
        await self._event("position").wait()
        await self._event("home").wait()
        self._say("ready (position and home)")

    async def check_params(self) -> None:
        assert self.vehicle is not None
        found = await self.vehicle.all_params()
        diffs = params.compare(self.expected_params, found)
        for d in diffs:
            log.error("parameter differs: %s", d)
        if self.flightlog is not None:
            self.flightlog.event(self.clock(), "params", differences=[str(d) for d in diffs])
        if diffs and not self.force:
            listing = "; ".join(str(d) for d in diffs)
            raise FlightAbort(EXIT_PARAMS, f"{len(diffs)} parameter(s) differ from "
                              f"{self.cfg.params_file or params.default_params_path()}: {listing}")
        if diffs:
            log.warning("--force: flying with %d differing parameter(s)", len(diffs))
        self._say("parameters ok" if not diffs else "parameters differ (forced)")

    async def wait_for_track(self) -> None:
        await self._event("track").wait()
        self._say("gate 1 tracked")

    async def arm(self) -> None:
        assert self.vehicle is not None
        try:
            await self.vehicle.arm()
        except VehicleError as e:
            raise FlightAbort(EXIT_ARM, f"arming refused: {e}") from None
        while not self.armed:
            await self._wait_telemetry()
        self._say("armed")

    async def take_off(self) -> None:
        assert self.vehicle is not None
        alt = self.cfg.plan.takeoff_alt_m
        try:
            await self.vehicle.takeoff(alt)
        except VehicleError as e:
            raise FlightAbort(EXIT_TAKEOFF, f"take-off refused: {e}") from None
        while True:
            latest = self.poses.latest()
            if latest is not None and -latest[1][2] >= alt - 0.3:
                break
            await self._wait_telemetry()
        self._say(f"at take-off altitude {alt:.1f} m")

    async def start_offboard(self) -> None:
        assert self.vehicle is not None
        t = self.cfg.timeouts
        # No full collection mid-flight (onboard.gcpause): the vehicle hovers under PX4's own
        # control here, so this is the moment the one collection may take its time.
        self.gc.begin()
        last: Exception | None = None
        for attempt in range(1, self.cfg.plan.offboard_retries + 1):
            try:
                async with asyncio.timeout(t.offboard_s):
                    # A fresh setpoint before every start(): MAVSDK refuses start() without one,
                    # and after a rejected switch it may have stopped re-sending.
                    await self.vehicle.set_velocity_ned((0.0, 0.0, 0.0))
                    await self.vehicle.start_offboard()
                break
            except (VehicleError, TimeoutError) as e:
                last = e
                log.warning("offboard start attempt %d failed: %r", attempt, e)
                await asyncio.sleep(0.2)
        else:
            raise FlightAbort(EXIT_OFFBOARD, f"offboard refused after "
                              f"{self.cfg.plan.offboard_retries} attempts: {last!r}")
        self.pipeline.begin_flight()
        assert self.flightlog is not None
        self.flightlog.event(self.clock(), "begin_flight")
        self._flight_done = asyncio.get_running_loop().create_future()
        self.flight_t0_s = self.clock()
        limit_s = self.cfg.failsafe.watchdog_periods * self.period_s
        self.watchdog = Watchdog(limit_s, self.vehicle.emergency_zero_and_hold, self.clock).start()
        self.watchdog.arm()
        self.phase = "fly"
        self.commanding = True
        self._say("offboard")
        if self.signalled is not None:
            self._flight_done.set_result("signal")

    async def fly(self) -> str:
        assert self._flight_done is not None
        return await self._flight_done

    async def finish(self, outcome: str) -> int:
        """Leave offboard according to ``outcome``; returns the exit code."""
        self.commanding = False
        self.phase = "finish"
        if self.watchdog is not None:
            self.watchdog.disarm()
        self.exit_reason = outcome
        assert self.flightlog is not None
        self.flightlog.event(self.clock(), "finish", outcome=outcome)
        if outcome == "takeover":
            log.warning("operator takeover (mode %s): stopped commanding, not touching the mode",
                        self.mode)
            self._say("operator takeover: stopped commanding")
            return EXIT_TAKEOVER
        if outcome == "done":
            action = self.cfg.plan.after_last_gate
        elif outcome == "signal":
            action = self.cfg.plan.on_signal
        else:
            action = "hold"
        await self._leave_offboard(action)
        if outcome in ("done", "signal"):
            return EXIT_OK
        log.error("flight ended by failsafe: %s (vehicle mode %s)", outcome, self.mode)
        self._say(f"failsafe: {outcome}")
        return EXIT_FAILSAFE

    async def _leave_offboard(self, action: str) -> None:
        assert self.vehicle is not None
        want = LAND if action == "land" else HOLD
        try:
            async with asyncio.timeout(self.cfg.timeouts.mode_s):
                with contextlib.suppress(VehicleError):
                    await self.vehicle.set_velocity_ned((0.0, 0.0, 0.0))
                if want == LAND:
                    await self.vehicle.land()
                else:
                    await self.vehicle.stop_offboard()
                while self.mode != want:
                    await self._wait_telemetry()
        except (TimeoutError, VehicleError) as e:
            log.error("could not confirm %s: %r", want, e)
            return
        self._say(want.lower())
        if want == LAND:
            try:
                async with asyncio.timeout(self.cfg.timeouts.takeoff_s):
                    while self.armed:
                        await self._wait_telemetry()
                self._say("landed")
            except TimeoutError:
                log.warning("still armed %s s after Land", self.cfg.timeouts.takeoff_s)

    async def _safe_state(self) -> None:
        """Hold unless already holding, landing, disarmed or handed to the operator."""
        v = self.vehicle
        if v is None or v.offboard is None or self.exit_reason == "takeover":
            return
        if not self.armed or self.mode in (HOLD, LAND):
            return
        try:
            async with asyncio.timeout(self.cfg.timeouts.mode_s):
                if self.mode == OFFBOARD:
                    await v.stop_offboard()
                else:
                    await v.hold()
                while self.mode not in (HOLD, LAND):
                    await self._wait_telemetry()
            self._say("hold")
        except (TimeoutError, VehicleError) as e:
            log.error("safe state: could not confirm Hold: %r", e)

    async def _wait_telemetry(self) -> None:
        ev = self._event("telemetry")
        ev.clear()
        await ev.wait()

    # ---------------------------------------------------------------------------------------
    # streams
    def _telemetry(self) -> None:
        self.last_telemetry_s = self.clock()
        self._event("telemetry").set()

    async def _stream_positions(self) -> None:
        assert self.vehicle is not None
        async for s in self.vehicle.positions():
            self.poses.add(self.clock(), np.array(s.pos_m), np.array(s.vel_m_s), self.yaw_rad)
            self._event("position").set()
            self._telemetry()

    async def _stream_attitude(self) -> None:
        assert self.vehicle is not None and self.vehicle.telemetry is not None
        async for e in self.vehicle.telemetry.subscribe_attitude_euler():
            self.yaw_rad = math.radians(e.yaw_deg)
            self.roll_rad = math.radians(e.roll_deg)
            self.pitch_rad = math.radians(e.pitch_deg)

    async def _stream_modes(self) -> None:
        assert self.vehicle is not None
        async for m in self.vehicle.flight_modes():
            if m != self.mode:
                log.info("flight mode %s", m)
                if self.flightlog is not None:
                    self.flightlog.event(self.clock(), "mode", mode=m)
            self.mode = m
            if m == OFFBOARD and self.commanding:
                self.seen_offboard = True
            self._telemetry()

    async def _stream_armed(self) -> None:
        assert self.vehicle is not None
        async for a in self.vehicle.armed_states():
            self.armed = a
            self._telemetry()

    async def _stream_home(self) -> None:
        assert self.vehicle is not None
        async for _ in self.vehicle.home_positions():
            self.home_seen = True
            self._event("home").set()

    async def _stream_connection(self) -> None:
        # MAVSDK's connection state follows heartbeats only (3 s): this catches F2, heartbeats
        # lost while telemetry still flows, which the telemetry-age check cannot see.
        assert self.vehicle is not None
        async for c in self.vehicle.connection_states():
            if not c:
                log.error("MAVSDK reports the autopilot disconnected (no heartbeat)")
            self.connected = c

    async def _camera(self) -> None:
        src = self.cfg.camera
        if src.source == "opencv":
            await self._camera_opencv()
            return
        loop = asyncio.get_running_loop()
        transport, proto = await loop.create_datagram_endpoint(
            lambda: _LatestDatagram(self.clock, self.counters), local_addr=(src.bind, src.port))
        parsing = False
        try:
            while True:
                await proto.event.wait()
                proto.event.clear()
                if proto.latest is None:
                    continue
                data, arrival_s = proto.latest
                proto.latest = None
                parsing = True
                await self._handle_datagram(data, arrival_s)
                parsing = False
        finally:
            transport.close()  # reads stop here: nothing arrives after the count below
            self.counters.datagrams_unparsed += int(proto.latest is not None) + int(parsing)

    async def _handle_datagram(self, data: bytes, arrival_s: float) -> None:
        n_gates = len(self.course.gates)
        t0 = time.perf_counter_ns()
        try:
            if self.cfg.camera.source == "udp-frames":
                msg = parse_frame_datagram(data)
                # Decode and ArUco off the loop thread (OpenCV releases the GIL): a tick is
                # never delayed by a frame.
                found = await asyncio.get_running_loop().run_in_executor(
                    self._executor, self._detect_jpeg, msg.jpeg)
            else:
                dmsg = parse_detection_datagram(data, n_gates)
                msg = dmsg  # type: ignore[assignment]
                found = [(d.gate_index, d.centre_cam_m) for d in dmsg.detections]
        except WireError as e:
            self.counters.bad_datagrams += 1
            br = self.counters.bad_by_reason
            br[e.reason] = br.get(e.reason, 0) + 1
            log.debug("datagram dropped: %s", e)
            return
        self.counters.frames += 1
        capture_s = msg.capture_time_s
        if capture_s > arrival_s + 0.01 or capture_s < arrival_s - 1.0:
            # Not our clock (another host) or absurd: fall back to arrival minus the latency.
            capture_s = arrival_s - self._latency_s()
        self._add_measurements(capture_s, found)
        _bounded_append(self.counters.detect_us, (time.perf_counter_ns() - t0) / 1e3)

    def _detect_jpeg(self, jpeg: bytes) -> list[tuple[int, np.ndarray]]:
        assert self.detector is not None
        return [(d.gate_index, d.centre_cam_m) for d in self.detector.detect(decode_jpeg(jpeg))]

    def _latency_s(self) -> float:
        lat = self.cfg.camera.latency_s
        return self.course.camera.latency_s if lat is None else lat

    def _add_measurements(self, capture_s: float, found: list[tuple[int, np.ndarray]]) -> None:
        pose = self.poses.at(capture_s)
        if pose is None:
            return
        pos, _, yaw = pose
        roll = pitch = 0.0
        if not self.cfg.camera.stabilised:
            roll, pitch = self.roll_rad, self.pitch_rad
        if not found:
            return
        # Plain floats: the numpy helpers cost ~100 us on a cold cache for one or two gates.
        world = camera_to_world([c for _, c in found], self.course.camera, pos, yaw, roll, pitch)
        for (gi, _), (z, rng) in zip(found, world, strict=True):
            if not (math.isfinite(z[0]) and math.isfinite(z[1]) and math.isfinite(z[2])):
                self.counters.detections_nonfinite += 1
                continue
            self.counters.detections += 1
            self.pending[int(gi)] = Measurement(
                int(gi), float(capture_s), (float(z[0]), float(z[1]), float(z[2])), float(rng))

    async def _camera_opencv(self) -> None:
        import cv2

        dev: int | str = int(self.cfg.camera.device) if self.cfg.camera.device.isdigit() \
            else self.cfg.camera.device
        cap = cv2.VideoCapture(dev)
        loop = asyncio.get_running_loop()
        try:
            while True:
                ok, frame = await loop.run_in_executor(self._executor, cap.read)
                arrival = self.clock()
                if not ok:
                    await asyncio.sleep(0.05)
                    continue
                assert self.detector is not None
                dets = await loop.run_in_executor(self._executor, self.detector.detect, frame)
                self.counters.frames += 1
                self._add_measurements(arrival - self._latency_s(),
                                       [(d.gate_index, d.centre_cam_m) for d in dets])
        finally:
            cap.release()

    # ---------------------------------------------------------------------------------------
    # control loop
    async def _control_loop(self) -> None:
        period = self.period_s
        next_s = self.clock()
        last_tick_s: float | None = None
        while True:
            next_s += period
            deadline_s = next_s  # before a skip-ahead moves next_s: lateness is against this
            now = self.clock()
            delay = next_s - now
            if delay > 0.0:
                await self._sleep_until(next_s, delay)
            else:
                self.counters.deadline_misses += 1
                self.counters.miss_streak += 1
                if -delay > period:
                    next_s = now  # skip the missed ticks instead of bursting them
                if last_tick_s is not None and now - last_tick_s < 0.5 * period:
                    # The previous tick ran late, moments ago (a stall before it): ticking
                    # again now would send two setpoints in a burst. This deadline is missed;
                    # wait for the next one on the grid (re-anchored above if the stall was
                    # longer than a period).
                    continue
                await asyncio.sleep(0)
            if delay > 0.0:
                self.counters.miss_streak = 0
            now = self.clock()
            self._note_lateness(now - deadline_s)
            if last_tick_s is not None and self.phase == "fly":
                _bounded_append(self.counters.interval_ms, (now - last_tick_s) * 1e3)
            last_tick_s = now
            self._tick(now)

    async def _sleep_until(self, deadline_s: float, delay_s: float) -> None:
        """Sleep to ``warm_lead_ms`` before the deadline, warm the pipeline (a shadow tick on
        copies: nothing changes), then spin to the deadline. The spin is bounded by twice the
        lead on the monotonic clock, so a frozen injected clock cannot hang the loop."""
        lead_s = self.cfg.limits.warm_lead_ms / 1e3
        if lead_s <= 0.0:
            await asyncio.sleep(delay_s)
            return
        if delay_s > lead_s:
            await asyncio.sleep(delay_s - lead_s)
        self.pipeline.warm(deadline_s)
        give_up = time.monotonic() + 2.0 * lead_s
        while self.clock() < deadline_s and time.monotonic() < give_up:
            pass

    def _note_lateness(self, late_s: float) -> None:
        c = self.counters
        _bounded_append(c.late_ms, late_s * 1e3)
        if late_s * 1e3 > self.cfg.limits.late_tick_ms:
            c.late_ticks += 1
            c.late_streak += 1
        else:
            c.late_streak = 0

    def _finish_flight(self, outcome: str) -> None:
        self.commanding = False
        if self._flight_done is not None and not self._flight_done.done():
            self._flight_done.set_result(outcome)

    def _flight_checks(self, now: float, out: TickOutput) -> str | None:
        if self.watchdog is not None and self.watchdog.tripped:
            return "watchdog"
        if self.mode == OFFBOARD:
            self.seen_offboard = True
        elif self.seen_offboard:
            return "takeover"
        elif self.flight_t0_s is not None and now - self.flight_t0_s > _OFFBOARD_CONFIRM_S:
            return "hold:offboard_not_confirmed"  # start() was acked, the mode never showed
        if now - self.last_telemetry_s > self.cfg.failsafe.link_lost_s:
            return "link_lost"
        if not self.connected:
            return "heartbeat_lost"
        if self.counters.miss_streak >= self.cfg.limits.max_deadline_misses:
            return "hold:deadline_misses"
        if self.counters.late_streak >= self.cfg.limits.max_late_ticks:
            return "hold:late_ticks"
        if out.done:
            return "done"
        if out.hold:
            return f"hold:{out.reason}"
        return None

    def _tick(self, now: float) -> None:
        latest = self.poses.latest()
        if latest is None:
            return
        t_pose, pos, vel, _ = latest
        # The pipeline wants the drone *now*: telemetry is up to one sample (33 ms) old.
        age_s = min(max(now - t_pose, 0.0), _MAX_EXTRAPOLATION_S)
        pos = pos + vel * age_s
        if self.watchdog is not None and self.commanding:
            self.watchdog.kick()  # the loop is alive; a send that hangs stops the next kick
        self._maybe_stall(now)
        t0 = time.perf_counter_ns()
        meas = list(self.pending.values())
        self.pending.clear()
        out = self.pipeline.tick(now, pos, vel, meas)
        self.counters.ticks += 1
        if out.coasting:
            self.counters.coasting_ticks += 1
        if self.pipeline.target < len(self.course.gates) and self.pipeline.has_track(
                self.pipeline.target):
            self._event("track").set()
        sent = False
        if self.phase == "fly":
            for k in out.passed:
                t_rel = now - (self.flight_t0_s or now)
                self.gates_passed.append((k, t_rel))
                self._say(f"gate {k + 1} passed at t={t_rel:.2f} s")
        if self.phase == "fly" and self.commanding:
            outcome = self._flight_checks(now, out)
            if outcome is not None:
                self._finish_flight(outcome)
            else:
                assert self.vehicle is not None
                t1 = time.perf_counter_ns()
                try:
                    self.vehicle.set_velocity_ned_now(out.velocity_m_s)
                    sent = True
                    self.counters.setpoints += 1
                except VehicleError as e:
                    log.error("setpoint not sent: %s", e)
                t2 = time.perf_counter_ns()
                _bounded_append(self.counters.send_us, (t2 - t1) / 1e3)
        t_end = time.perf_counter_ns()
        _bounded_append(self.counters.tick_us, (t_end - t0) / 1e3)
        assert self.flightlog is not None
        self.flightlog.write(flightlog.tick_record(now, self.phase, self.mode, pos, vel, meas, out,
                                                   sent, (t_end - t0) / 1e3))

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

    # ---------------------------------------------------------------------------------------
    def summary(self, code: int) -> dict[str, Any]:
        c = self.counters
        tick_lat = {k: flightlog.percentiles(v) for k, v in
                    (("tick_us", c.tick_us), ("detect_us", c.detect_us), ("send_us", c.send_us),
                     ("interval_ms", c.interval_ms), ("late_ms", c.late_ms))}
        return {
            "exit_code": code,
            "exit_reason": self.exit_reason,
            "gates_passed": [{"gate": k, "t_s": t} for k, t in self.gates_passed],
            "n_gates": len(self.course.gates) if hasattr(self, "course") else None,
            "ticks": c.ticks, "setpoints": c.setpoints, "frames": c.frames,
            "detections": c.detections, "bad_datagrams": c.bad_datagrams,
            "datagrams_received": c.datagrams_received,
            "datagrams_superseded": c.datagrams_superseded,
            "datagrams_unparsed": c.datagrams_unparsed,
            "detections_nonfinite": c.detections_nonfinite,
            "bad_by_reason": dict(c.bad_by_reason),
            "deadline_misses": c.deadline_misses, "coasting_ticks": c.coasting_ticks,
            "late_ticks": c.late_ticks,
            "realtime_priority": self.realtime_priority,
            "nonfinite_actions": self.pipeline.safety.nonfinite_total
            if hasattr(self, "pipeline") else 0,
            "watchdog_tripped": bool(self.watchdog and self.watchdog.tripped),
            # When it tripped (the flight clock) and how stale the loop was then: a trip before
            # anything else went wrong points at a stall or a pause of the host.
            "watchdog_tripped_at_s": self.watchdog.tripped_at_s if self.watchdog else None,
            "watchdog_stale_s": round(self.watchdog.stale_s, 4) if self.watchdog else 0.0,
            "gc": self.gc.summary(),
            "latency": tick_lat,
            "log_failed": bool(self.flightlog and self.flightlog.failed),
            "log_flushes": self.flightlog.flushes if self.flightlog else 0,
            "log_flush_max_ms": round(self.flightlog.flush_max_ms, 3) if self.flightlog else 0.0,
        }


def _set_fifo(prio: int) -> tuple[tuple[int, Any] | None, str]:
    """SCHED_FIFO at ``prio`` for the calling thread: (the policy and parameters it had, "")
    or (None, why not)."""
    if not hasattr(os, "sched_setscheduler"):
        return None, "this platform has no sched_setscheduler"
    try:
        before = (os.sched_getscheduler(0), os.sched_getparam(0))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except OSError as e:  # PermissionError (EPERM) without the privilege
        return None, f"{e.strerror or e} (needs root, CAP_SYS_NICE or an rtprio limit)"
    return before, ""


def realtime_refusal(prio: int) -> str:
    """Why ``limits.realtime_priority = prio`` would not be applied here ("" if it would).
    Tried on a thread of its own, which ends with the try: the caller's scheduling is never
    touched."""
    box: list[str] = []
    t = threading.Thread(target=lambda: box.append(_set_fifo(prio)[1]), name="kfrl-rt-probe")
    t.start()
    t.join()
    return box[0]


def check(cfg: FlightConfig) -> tuple[int, str]:
    """``--check`` without a vehicle: config, course, parameter file, model, and whether the
    configured real-time priority can be had (a warning, not a refusal: the flight would run
    at normal priority, as it says then too)."""
    d = Daemon(cfg)
    try:
        d.load()
    except FlightAbort as e:
        return e.code, e.reason
    msg = (f"ok: course {d.course.name!r} ({len(d.course.gates)} gates), model "
           f"{d.policy.path} ({d.policy.scenario.name}, sha256 {d.policy.sha256[:12]}), "
           f"{len(d.expected_params)} expected parameters")
    prio = cfg.limits.realtime_priority
    if prio:
        why = realtime_refusal(prio)
        msg += (f"\nwarning: limits.realtime_priority = {prio} not available: {why}; the "
                "control loop would run at normal priority" if why else
                f"; limits.realtime_priority = {prio} available (SCHED_FIFO)")
    return EXIT_OK, msg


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

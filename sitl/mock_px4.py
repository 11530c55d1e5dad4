"""A mocked PX4 multicopter that speaks real MAVLink 2 over UDP (pymavlink), for MAVSDK clients.

``MockPX4`` is a composition; each part's module docstring records the PX4 behaviour and the
protocol quirks it emulates (shared/notes/MAVSDK4_AND_PX4_FACTS.md is the reference):

=========================  ===================================================================
``sitl.link``              the UDP socket, kernel receive stamps, the drop and delay faults
``sitl.router``            MAVLink in: which message goes to which part, COMMAND_ACKs
``sitl.commander``         commands, modes, arming, offboard rules, failsafes, geofence
``sitl.flight_model``      the velocity response, P loops, yaw, attitude, ground contact
``sitl.telemetry``         message builders, the stream table, heartbeats, STATUSTEXT
``sitl.param_server``      the parameter protocol (PX4's bytewise INT32 encoding)
``sitl.faults``            the control port's handlers
``sitl.ground_truth``      what really happened, for the tests and ``--out``
=========================  ===================================================================

Time: every part reads one injected clock (``clock``, default ``time.monotonic``, the host
clock the daemon and the camera share); only the kernel's receive stamps keep their own
CLOCK_REALTIME -> CLOCK_MONOTONIC conversion, and are off with any other clock. Physics runs
at ``physics_rate_hz`` on absolute deadlines (t0 + k dt, so the rate never drifts).

Frames: the vehicle's local NED frame *is* the course frame, with its origin at the home
position (on the ground, z = 0 is the ground, z < 0 is up).
"""

from __future__ import annotations

import logging
import select
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from onboard.course import Course
from sitl import params as px
from sitl.clock import Clock
from sitl.commander import FORCE_DISARM_MAGIC, NO_RC_FALLBACK_DELAY_S, PX4_MODES, Commander
from sitl.faults import ControlHandlers
from sitl.flight_model import FlightModel
from sitl.ground_truth import GroundTruth
from sitl.link import Link
from sitl.param_server import ParamServer
from sitl.router import Router
from sitl.signing import MockSigning
from sitl.telemetry import DEFAULT_STREAM_RATES_HZ, MAX_STREAM_RATE_HZ, Telemetry
from sitl.world import load_sitl_course, sample_gates

__all__ = ["DEFAULT_STREAM_RATES_HZ", "FORCE_DISARM_MAGIC", "MAX_STREAM_RATE_HZ",
           "NO_RC_FALLBACK_DELAY_S", "PX4_MODES", "MockConfig", "MockPX4"]

log = logging.getLogger(__name__)

_MAX_CATCH_UP_STEPS = 10  # physics steps replayed at once after a late wake, at most


@dataclass(frozen=True)
class MockConfig:
    """Everything a mock needs; the CLI maps its options one to one onto these fields."""

    api_port: int = 14540  # MAVSDK's udpin port (what the mock sends to)
    gcs_port: int | None = None  # optionally also stream to a ground station
    host: str = "127.0.0.1"  # where the clients listen, and the mock's bind address
    bind_port: int = 0  # 0 = ephemeral
    sysid: int = 1
    params_path: Path | None = None  # None = firmware_params/kfrl.params
    course_path: Path | str | None = None  # a TOML path or a bundled name; None = the default
    seed: int = 0
    omega_rad_s: float | None = None
    static_gates: bool = False
    physics_rate_hz: float = 100.0
    attitude_rate_hz: float = 100.0
    trajectory_rate_hz: float = 50.0
    home_lat_deg: float = 47.397742  # PX4 SITL's default home (Zurich)
    home_lon_deg: float = 8.545594
    home_alt_m: float = 488.0
    out_dir: Path | None = None
    camera: str = "off"  # frames | detections | off
    camera_port: int = 5600
    camera_rate_hz: float = 20.0
    stream_rates_hz: dict[int, float] = field(default_factory=dict)  # overrides
    signing_key_path: Path | None = None  # PX4 key file (sitl.signing); None: never signs

    def __post_init__(self) -> None:
        for name in ("api_port", "camera_port"):
            v = getattr(self, name)
            if not 1 <= v <= 65535:
                raise ValueError(f"{name}: must be in [1, 65535], got {v}")
        if self.gcs_port is not None and not 1 <= self.gcs_port <= 65535:
            raise ValueError(f"gcs_port: must be in [1, 65535], got {self.gcs_port}")
        if not 0 <= self.bind_port <= 65535:
            raise ValueError(f"bind_port: must be in [0, 65535], got {self.bind_port}")
        if not 1 <= self.sysid <= 254:
            raise ValueError(f"sysid: must be in [1, 254], got {self.sysid}")
        if not 50.0 <= self.physics_rate_hz <= 1000.0:
            raise ValueError(f"physics_rate_hz: must be in [50, 1000], got {self.physics_rate_hz}")
        if not 1.0 <= self.attitude_rate_hz <= MAX_STREAM_RATE_HZ:
            raise ValueError(f"attitude_rate_hz: must be in [1, 200], got {self.attitude_rate_hz}")
        if not 1.0 <= self.trajectory_rate_hz <= self.physics_rate_hz:
            raise ValueError("trajectory_rate_hz: must be in [1, physics_rate_hz]")
        if self.camera not in ("frames", "detections", "off"):
            raise ValueError(f"camera: must be frames, detections or off, got {self.camera!r}")
        if not 1.0 <= self.camera_rate_hz <= 120.0:
            raise ValueError(f"camera_rate_hz: must be in [1, 120], got {self.camera_rate_hz}")
        if self.omega_rad_s is not None and not 0.0 <= self.omega_rad_s <= 10.0:
            raise ValueError(f"omega_rad_s: must be in [0, 10], got {self.omega_rad_s}")



class MockPX4:
    """The mock autopilot. ``start()`` runs it in a background thread (in-process tests);
    ``run()`` runs it in the calling thread until ``stop()`` (the CLI)."""

    def __init__(self, config: MockConfig | None = None, course: Course | None = None,
                 clock: Clock = time.monotonic) -> None:
        self.config = cfg = config or MockConfig()
        self.course = course or load_sitl_course(cfg.course_path)
        self.clock = clock
        self.params_path = Path(cfg.params_path) if cfg.params_path else px.default_params_path()
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.t0_s = clock()
        rng = np.random.default_rng(cfg.seed)
        self.gates = sample_gates(self.course, rng, 1, dynamic=not cfg.static_gates,
                                  omega_rad_s=cfg.omega_rad_s)
        self.truth = GroundTruth(self.course, self.gates, self.t0_s)
        self.counters: dict[str, int] = {
            "rx_messages": 0, "rx_bad": 0, "tx_messages": 0, "overruns": 0, "resyncs": 0,
            "setpoints_rejected": 0, "foreign_messages": 0, "rx_unstamped": 0,
        }
        dests = [(cfg.host, cfg.api_port)]
        if cfg.gcs_port is not None:
            dests.append((cfg.host, cfg.gcs_port))
        # kernel stamps are on CLOCK_MONOTONIC: meaningless against any other clock
        self.link = Link(cfg.host, cfg.bind_port, dests, self.counters, clock,
                         kernel_stamps=clock is time.monotonic)
        self._dt_s = 1.0 / cfg.physics_rate_hz
        tx = mavlink.MAVLink(None, srcSystem=cfg.sysid, srcComponent=1)  # one sequence
        self.param_server = ParamServer(self.params_path, tx, cfg.sysid)
        self.flight = FlightModel(self._dt_s, self.param_server.get)
        self.param_server.on_change = self.flight.set_limits  # the limits follow, as on PX4
        self.telemetry = Telemetry(cfg, tx, self.flight, lambda: self.commander,
                                   self.truth, self.link, self._lock, clock, self.t0_s)
        self.commander = Commander(self.flight, self.param_server.get, self.truth,
                                   self.telemetry, cfg.home_alt_m)
        self.router = Router(cfg.sysid, self.commander, self.telemetry, self.param_server,
                             self.truth, self.counters, self._lock, clock)
        self.signing = MockSigning(cfg.signing_key_path, self.router.parser, tx, self.counters)
        self.router.signing = self.signing
        self.handlers = ControlHandlers(self)
        self.camera_streamer: Any = None
        if cfg.camera != "off":
            from sitl.camera_stream import CameraStreamer

            self.camera_streamer = CameraStreamer(
                self.course, self.gates, self.t0_s, self.pose, cfg.camera, cfg.host,
                cfg.camera_port, cfg.camera_rate_hz, cfg.seed, clock=clock)
        # now, not t0: the streams' phase starts when the mock is ready (after the kernel-stamp
        # probe), as it always has; the daemon's timeline relative to the gates' swing follows
        self.reset_vehicle(np.zeros(3), clock())

    def reset_vehicle(self, pos_m: np.ndarray, now_s: float, hovering: bool = False) -> None:
        """Disarmed (or ``hovering``: armed in Hold) at ``pos_m``, streams restarted."""
        self.flight.reset(pos_m, self.param_server.values())
        self.commander.reset(now_s, hovering=hovering)
        self.telemetry.reset_streams(now_s)
        self.truth.new_flight()
        self._next_traj_s = now_s

    @property
    def mavlink_port(self) -> int:
        return self.link.port

    @property
    def kernel_rx_stamps(self) -> bool:
        return self.link.kernel_rx_stamps

    # ---------------------------------------------------------------------------------------
    # Lifecycle

    def __enter__(self) -> MockPX4:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> MockPX4:
        """Run in a daemon thread; returns self so ``mock = MockPX4(cfg).start()`` reads well."""
        self._thread = threading.Thread(target=self.run, name="mock-px4", daemon=True)
        self._thread.start()
        return self

    def request_stop(self) -> None:
        """Ask the loop to end (safe from any thread, also under the lock)."""
        self._stop.set()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def run(self) -> None:
        """The real-time loop: receive MAVLink as it arrives, step physics on absolute deadlines,
        send what is due."""
        if self.camera_streamer is not None:
            self.camera_streamer.start()
        period = self._dt_s
        next_t = self.clock()
        try:
            while not self._stop.is_set():
                timeout = max(0.0, next_t - self.clock())
                ready, _, _ = select.select([self.link.sock], [], [], timeout)
                if ready:
                    self._drain()
                now = self.clock()
                if self.link.delayed:
                    self._flush_delayed(now)
                next_t = self._catch_up(now, next_t, period)
        finally:
            self._shutdown()

    def _catch_up(self, now_s: float, next_t: float, period_s: float) -> float:
        """Step every physics deadline up to ``now_s`` (at most a few); the next deadline."""
        steps = 0
        while now_s >= next_t and steps < _MAX_CATCH_UP_STEPS:
            with self._lock:
                self._tick(next_t)
            next_t += period_s
            steps += 1
        if steps > 1:
            self.counters["overruns"] += steps - 1
        if now_s >= next_t + period_s:
            # Paused for a long time (e.g. the machine was suspended): resynchronise instead
            # of replaying seconds of physics at once.
            self.counters["resyncs"] += 1
            next_t = now_s + period_s
        return next_t

    def _drain(self) -> None:
        self.link.drain(self.router.receive)

    def _flush_delayed(self, now_s: float) -> None:
        self.link.flush_delayed(now_s, self.router.receive)

    def _tick(self, t_s: float) -> None:
        self.commander.step(t_s)
        f = self.flight
        self.truth.step(t_s, f.position_m, flying=not f.landed)
        if t_s >= self._next_traj_s:
            self.truth.sample(t_s, f.position_m, f.velocity_m_s, f.yaw_rad, self.commander.mode,
                              f.armed)
            self._next_traj_s = t_s + 1.0 / self.config.trajectory_rate_hz - 1e-6
        self.telemetry.send_due(t_s)

    def _shutdown(self) -> None:
        if self.camera_streamer is not None:
            self.camera_streamer.stop()
        self.link.close()
        if self.config.out_dir is not None:
            with self._lock:
                try:
                    self.truth.write(self.config.out_dir, self.summary_extra())
                except OSError as e:
                    log.error("ground truth: cannot write %s: %s", self.config.out_dir, e)
        log.info("mock PX4 stopped")

    def summary_extra(self) -> dict[str, Any]:
        return {
            "params_file": str(self.params_path), "seed": self.config.seed,
            "home": {"lat_deg": self.config.home_lat_deg, "lon_deg": self.config.home_lon_deg,
                     "alt_m": self.config.home_alt_m},
            "counters": dict(self.counters), "final": self.status(),
        }

    # ---------------------------------------------------------------------------------------
    # Control interface (called from the control server's threads)

    def status(self) -> dict[str, Any]:
        with self._lock:
            now = self.clock()
            f, sp_times = self.flight, self.commander.setpoint_times
            return {
                "mode": self.commander.mode, "armed": f.armed,
                "landed": self.commander.landed,  # the land detector's, as PX4 reports it
                "on_ground": f.landed, "home_m": self.commander.home_m.tolist(),
                "position_m": f.position_m.tolist(), "velocity_m_s": f.velocity_m_s.tolist(),
                "reported_position_m": f.reported_position_m.tolist(),
                "yaw_rad": f.yaw_rad, "time_s": now, "t0_s": self.t0_s,
                "last_setpoint_age_s": (now - sp_times[-1]) if sp_times else None,
                "setpoints_received": self.truth.setpoints_total,
                "faults": self.handlers.faults(),
                "counters": dict(self.counters), "mavlink_port": self.mavlink_port,
                "kernel_rx_stamps": self.kernel_rx_stamps, "signing": self.signing.enabled,
            }

    def control(self, cmd: str, args: dict[str, Any]) -> Any:
        """One control request (the JSON-lines server's dispatcher); raises ValueError on a bad
        command or argument, naming it."""
        table = self.handlers.table
        fn = table.get(cmd)
        if fn is None:
            raise ValueError(f"cmd: unknown command {cmd!r}, expected one of {sorted(table)}")
        with self._lock:
            return fn(**args)

    def pose(self) -> tuple[np.ndarray, float]:
        """Position and yaw, for the camera streamer."""
        with self._lock:
            return self.flight.position_m, self.flight.yaw_rad

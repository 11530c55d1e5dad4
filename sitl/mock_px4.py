"""A mocked PX4 multicopter that speaks real MAVLink 2 over UDP (pymavlink), for MAVSDK clients.

What it emulates (shared/notes/MAVSDK4_AND_PX4_FACTS.md is the reference):

- HEARTBEAT 1 Hz from ``sysid``/compid 1 as a PX4 quadrotor, ``custom_mode = main << 16 |
  sub << 24``, plus an extra heartbeat on every arm or mode change (cuts MAVSDK's view lag).
- COMMAND_LONG / COMMAND_INT with a COMMAND_ACK targeted at the sender: ARM_DISARM (400),
  NAV_TAKEOFF (22), NAV_LAND (21), NAV_RETURN_TO_LAUNCH (20), DO_SET_MODE (176),
  REQUEST_MESSAGE (512), SET_MESSAGE_INTERVAL (511), REQUEST_AUTOPILOT_CAPABILITIES (520);
  UNSUPPORTED for the rest. Commands for another system or component are ignored.
- Offboard: SET_POSITION_TARGET_LOCAL_NED with PX4's type_mask and frame rules; the switch to
  OFFBOARD (and arming while OFFBOARD is selected) needs a fresh setpoint stream (>2 Hz); in
  OFFBOARD a setpoint older than COM_OF_LOSS_T triggers COM_OBL_RC_ACT and a STATUSTEXT (no-RC
  fallback: the Position/Altitude/Stabilized choices hold, then return after
  ``NO_RC_FALLBACK_DELAY_S``); the geofence (GF_*) and auto-disarm (COM_DISARM_*) work too.
- Parameter protocol with PX4's bytewise INT32 encoding; a PARAM_SET whose type differs from the
  stored one gets no reply (PX4 does the same).
- Telemetry at PX4's rates on the API link; TIMESYNC and PING answers.

Frames: the vehicle's local NED frame *is* the course frame, with its origin at the home
position (on the ground, z = 0 is the ground, z < 0 is up); GLOBAL_POSITION_INT and HOME_POSITION
are derived from a fixed home latitude/longitude/altitude with a flat-earth approximation.

Dynamics: ``sitl.world.VehicleBatch`` (the PX4-SIH-fitted velocity response, limits from the
parameters) stepped at ``physics_rate_hz`` on absolute deadlines; ground contact at z = 0, a
landed state, free fall under gravity when disarmed in the air, yaw with a rate limit, and small
position loops for Hold / Takeoff / Land / RTL. Velocity setpoints go straight into the
velocity response (what PX4's offboard velocity control does); position setpoints go through a
P loop first. Acceleration-only setpoints are not modelled (zero velocity).
"""

from __future__ import annotations

import logging
import math
import select
import socket
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from onboard.course import Course, load_course
from sitl import params as px
from sitl.ground_truth import GroundTruth
from sitl.world import GRAVITY_M_S2, VehicleBatch, VehicleParams, sample_gates

log = logging.getLogger(__name__)

M = mavlink  # short alias for the enums

#: PX4 (main mode, sub mode) for the modes the mock knows.
PX4_MODES: dict[str, tuple[int, int]] = {
    "POSCTL": (3, 0),
    "OFFBOARD": (6, 0),
    "TAKEOFF": (4, 2),
    "HOLD": (4, 3),
    "RTL": (4, 5),
    "LAND": (4, 6),
}
_MODE_BY_PX4 = {v: k for k, v in PX4_MODES.items()}

FORCE_DISARM_MAGIC = 21196  # param2 of ARM_DISARM that forces a disarm in the air

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (POSITION_TARGET_TYPEMASK)
_IGNORE_POS = (1, 2, 4)
_IGNORE_VEL = (8, 16, 32)
_IGNORE_YAW = 1024
_IGNORE_YAW_RATE = 2048
_FORCE_SET = 512
_OFFBOARD_FRAMES = (
    M.MAV_FRAME_LOCAL_NED,
    M.MAV_FRAME_LOCAL_OFFSET_NED,
    M.MAV_FRAME_BODY_NED,
    M.MAV_FRAME_BODY_OFFSET_NED,
)

#: Earth radius for the flat-earth local <-> geodetic conversion.
_EARTH_RADIUS_M = 6_371_000.0

#: Default stream rates (Hz) on the API link, as PX4's "onboard" MAVLink mode sends them.
DEFAULT_STREAM_RATES_HZ: dict[int, float] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    M.MAVLINK_MSG_ID_ATTITUDE: 100.0,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    M.MAVLINK_MSG_ID_ODOMETRY: 30.0,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    M.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
    M.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
}
MAX_STREAM_RATE_HZ = 200.0
_RECV_BYTES = 2048
_MAX_DATAGRAMS_PER_WAKE = 256
# Kernel receive timestamps (Linux): SO_TIMESTAMPNS puts the datagram's arrival time, a
# CLOCK_REALTIME struct timespec, into the ancillary data of recvmsg. Python's socket module
# does not name the option; 35 is its value in asm-generic (x86, arm, riscv).
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("@ll")
_ANCILLARY_BYTES = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0


def _kernel_stamp_ns(ancdata: list[tuple[int, int, bytes]]) -> int | None:
    """The SO_TIMESTAMPNS receive stamp (CLOCK_REALTIME, ns) in ``recvmsg``'s ancillary data."""
    for level, ctype, cdata in ancdata:
        if level == socket.SOL_SOCKET and ctype == _SO_TIMESTAMPNS \
                and len(cdata) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(cdata)
            return sec * 1_000_000_000 + nsec
    return None


_MAX_STAMP_AGE_S = 5.0  # an older (or future) kernel stamp means the wall clock stepped

# The sensors PX4 reports present/enabled/healthy in SYS_STATUS (what MAVSDK's health reads).
_SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_AHRS
    | M.MAV_SYS_STATUS_SENSOR_BATTERY
    | M.MAV_SYS_STATUS_PREARM_CHECK  # MAVSDK's health.is_armable reads this bit
)

# Position-loop gains of the mock's own controllers (Hold, Takeoff, Land, RTL, position setpoints)
_KP_XY_1_S = 1.0
_KP_Z_1_S = 1.5
_KP_YAW_1_S = 2.0
_HOLD_LOOKAHEAD_S = 0.4  # Hold brakes to a point ahead of the vehicle instead of snapping back
_TAKEOFF_DONE_M = 0.1
_TAKEOFF_CLIMB_CMD_M_S = -0.1  # an upward command stronger than this lifts the vehicle off
#: Without RC, PX4 cannot fall back to Position/Altitude/Stabilized on offboard loss: it holds,
#: then returns (real SIH: RTL ~2 s after the setpoints stopped with COM_OF_LOSS_T = 1 s).
NO_RC_FALLBACK_DELAY_S = 1.0
_SETPOINT_STREAM_S = 0.5  # >2 Hz: the latest setpoint must be younger than this


@dataclass(frozen=True)
class MockConfig:
    """Everything a mock needs; the CLI maps its options one to one onto these fields."""

    api_port: int = 14540  # MAVSDK's udpin port (what the mock sends to)
    gcs_port: int | None = None  # optionally also stream to a ground station
    host: str = "127.0.0.1"  # where the clients listen, and the mock's bind address
    bind_port: int = 0  # 0 = ephemeral
    sysid: int = 1
    params_path: Path | None = None  # None = firmware_params/kfrl.params
    course_path: Path | None = None  # None = the bundled default course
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


@dataclass
class _Setpoint:
    """The last valid offboard setpoint, resolved into the local NED frame at arrival."""

    t_s: float
    pos_m: np.ndarray  # NaN where not used
    vel_m_s: np.ndarray  # NaN where not used
    yaw_rad: float  # NaN = not used
    yaw_rate_rad_s: float  # NaN = not used


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _clamp_velocity(v: np.ndarray, xy_max: float, up_max: float, down_max: float) -> np.ndarray:
    out = v.copy()
    h = math.hypot(out[0], out[1])
    if h > xy_max > 0:
        out[:2] *= xy_max / h
    out[2] = min(max(out[2], -up_max), down_max)
    return out


def _euler_to_quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


class MockPX4:
    """The mock autopilot. ``start()`` runs it in a background thread (in-process tests);
    ``run()`` runs it in the calling thread until ``stop()`` (the CLI)."""

    def __init__(self, config: MockConfig | None = None, course: Course | None = None) -> None:
        self.config = cfg = config or MockConfig()
        self.course = course or load_course(cfg.course_path)
        self.params_path = Path(cfg.params_path) if cfg.params_path else px.default_params_path()
        self._boot_params = px.load_params(self.params_path)
        self.params: dict[str, px.ParamValue] = dict(self._boot_params)
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.t0_s = time.monotonic()
        rng = np.random.default_rng(cfg.seed)
        self.gates = sample_gates(self.course, rng, 1, dynamic=not cfg.static_gates,
                                  omega_rad_s=cfg.omega_rad_s)
        self.truth = GroundTruth(self.course, self.gates, self.t0_s)
        self._tx = mavlink.MAVLink(None, srcSystem=cfg.sysid, srcComponent=1)
        self._rx = mavlink.MAVLink(None)
        self._rx.robust_parsing = True
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((cfg.host, cfg.bind_port))
        self._sock.setblocking(False)
        self.kernel_rx_stamps = self._enable_kernel_stamps()
        self._t_arrival_s = 0.0  # socket arrival of the datagram being handled (see _receive)
        self.mavlink_port: int = self._sock.getsockname()[1]
        self._dests = [(cfg.host, cfg.api_port)]
        if cfg.gcs_port is not None:
            self._dests.append((cfg.host, cfg.gcs_port))
        self._dt_s = 1.0 / cfg.physics_rate_hz
        self._streams: dict[int, list[float]] = {}  # msgid -> [period_s, next_due_s]
        self._builders: dict[int, Callable[[], Any]] = {
            M.MAVLINK_MSG_ID_HEARTBEAT: self._msg_heartbeat,
            M.MAVLINK_MSG_ID_ATTITUDE: self._msg_attitude,
            M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._msg_attitude_quaternion,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._msg_local_position,
            M.MAVLINK_MSG_ID_ODOMETRY: self._msg_odometry,
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._msg_global_position,
            M.MAVLINK_MSG_ID_SYS_STATUS: self._msg_sys_status,
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._msg_extended_sys_state,
            M.MAVLINK_MSG_ID_GPS_RAW_INT: self._msg_gps_raw,
            M.MAVLINK_MSG_ID_HOME_POSITION: self._msg_home_position,
            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._msg_autopilot_version,
        }
        self._commands: dict[int, Callable[[Any, tuple], int]] = {
            M.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            M.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
            M.MAV_CMD_NAV_LAND: self._cmd_land,
            M.MAV_CMD_NAV_RETURN_TO_LAUNCH: self._cmd_rtl,
            M.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
            M.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            M.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
        }
        # faults (control interface)
        self.drop_all = False
        self.drop_heartbeats = False
        self.delay_s = 0.0  # one-way latency added to all traffic, both directions
        self._rx_delayed: deque[tuple[float, bytes, tuple[str, int]]] = deque(maxlen=100_000)
        self._tx_delayed: deque[tuple[float, bytes, list[tuple[str, int]]]] = deque(maxlen=100_000)
        self.nacked: set[int] = set()
        self.ignored: set[int] = set()
        self.drift_m_s = np.zeros(3)
        self.drift_offset_m = np.zeros(3)
        self.counters: dict[str, int] = {
            "rx_messages": 0, "rx_bad": 0, "tx_messages": 0, "overruns": 0, "resyncs": 0,
            "setpoints_rejected": 0, "foreign_messages": 0, "rx_unstamped": 0,
        }
        self.camera_streamer: Any = None
        if cfg.camera != "off":
            from sitl.camera_stream import CameraStreamer

            self.camera_streamer = CameraStreamer(
                self.course, self.gates, self.t0_s, self.pose, cfg.camera, cfg.host,
                cfg.camera_port, cfg.camera_rate_hz, cfg.seed)
        self._pending_after_ack: list[Any] = []
        self._reset_state(np.zeros(3))

    # ---------------------------------------------------------------------------------------
    # State

    def _reset_state(self, pos_m: np.ndarray) -> None:
        cfg = self.config
        pv = px.values(self.params)
        self.vehicle = VehicleBatch(
            1, dt_s=self._dt_s, dynamics="px4",
            params=VehicleParams().with_limits_from_params(pv),
        )
        pos = np.asarray(pos_m, dtype=np.float64).reshape(3).copy()
        pos[2] = min(pos[2], 0.0)
        self.vehicle.reset(np.ones(1, dtype=bool), pos[None, :])
        self.landed = pos[2] >= 0.0
        self.armed = False
        self.mode = "HOLD"
        self.yaw_rad = 0.0
        self.yaw_rate_rad_s = 0.0
        self.roll_rad = 0.0
        self.pitch_rad = 0.0
        self._fall_vel_m_s = np.zeros(3)
        self._prev_vel_m_s = np.zeros(3)
        self._hold_target_m = pos.copy()
        self._yaw_target_rad = 0.0
        self._takeoff_target_m = pos.copy()
        self._setpoint: _Setpoint | None = None
        self._setpoint_times: deque[float] = deque(maxlen=2)
        self._t_armed_s = -math.inf
        self._t_landed_s = time.monotonic()
        self._took_off_since_arm = False
        self._fence_breached = False
        self._failsafe_latched = False
        self._fallback_rtl_at_s: float | None = None
        self.sim_t_s = time.monotonic()
        now = time.monotonic()
        self._streams = {}
        rates = dict(DEFAULT_STREAM_RATES_HZ)
        rates[M.MAVLINK_MSG_ID_ATTITUDE] = cfg.attitude_rate_hz
        rates.update(cfg.stream_rates_hz)
        for msgid, hz in rates.items():
            if hz > 0:
                self._streams[msgid] = [1.0 / min(hz, MAX_STREAM_RATE_HZ), now]
        self._next_traj_s = now

    @property
    def position_m(self) -> np.ndarray:
        return self.vehicle.pos_m[0].copy()

    @property
    def velocity_m_s(self) -> np.ndarray:
        if self.landed:
            return np.zeros(3)
        if not self.armed:
            return self._fall_vel_m_s.copy()
        return self.vehicle.vel_m_s[0].copy()

    @property
    def reported_position_m(self) -> np.ndarray:
        """What the estimator reports: the truth plus the injected drift (fault ``drift``)."""
        return self.position_m + self.drift_offset_m

    @property
    def reported_velocity_m_s(self) -> np.ndarray:
        return self.velocity_m_s + self.drift_m_s

    def param(self, name: str, default: float = 0.0) -> float:
        v = self.params.get(name)
        return float(v[0]) if v is not None else default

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

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def run(self) -> None:
        """The real-time loop: receive MAVLink as it arrives, step physics on absolute deadlines
        (t0 + k dt, so the rate never drifts), send what is due."""
        if self.camera_streamer is not None:
            self.camera_streamer.start()
        period = self._dt_s
        next_t = time.monotonic()
        try:
            while not self._stop.is_set():
                timeout = max(0.0, next_t - time.monotonic())
                ready, _, _ = select.select([self._sock], [], [], timeout)
                if ready:
                    self._drain()
                now = time.monotonic()
                if self._rx_delayed or self._tx_delayed:
                    self._flush_delayed(now)
                steps = 0
                while now >= next_t and steps < 10:
                    with self._lock:
                        self._tick(next_t)
                    next_t += period
                    steps += 1
                if steps > 1:
                    self.counters["overruns"] += steps - 1
                if now >= next_t + period:
                    # Paused for a long time (e.g. the machine was suspended): resynchronise
                    # instead of replaying seconds of physics at once.
                    self.counters["resyncs"] += 1
                    next_t = now + period
        finally:
            self._shutdown()

    def _shutdown(self) -> None:
        if self.camera_streamer is not None:
            self.camera_streamer.stop()
        try:
            self._sock.close()
        except OSError:
            pass
        if self.config.out_dir is not None:
            with self._lock:
                try:
                    self.truth.write(self.config.out_dir, self._summary_extra())
                except OSError as e:
                    log.error("ground truth: cannot write %s: %s", self.config.out_dir, e)
        log.info("mock PX4 stopped")

    def _summary_extra(self) -> dict[str, Any]:
        return {
            "params_file": str(self.params_path), "seed": self.config.seed,
            "home": {"lat_deg": self.config.home_lat_deg, "lon_deg": self.config.home_lon_deg,
                     "alt_m": self.config.home_alt_m},
            "counters": dict(self.counters), "final": self.status(),
        }

    # ---------------------------------------------------------------------------------------
    # Sending

    def _send(self, msg: Any, dests: list[tuple[str, int]] | None = None) -> None:
        if self.drop_all:
            return
        if self.drop_heartbeats and msg.get_msgId() == M.MAVLINK_MSG_ID_HEARTBEAT:
            return
        with self._lock:
            buf = msg.pack(self._tx)
            self._tx.seq = (self._tx.seq + 1) % 256
        if self.delay_s > 0.0 or self._tx_delayed:
            self._tx_delayed.append((time.monotonic() + self.delay_s, buf, dests or self._dests))
            return
        self._sendto(buf, dests or self._dests)

    def _sendto(self, buf: bytes, dests: list[tuple[str, int]]) -> None:
        for addr in dests:
            try:
                self._sock.sendto(buf, addr)
            except OSError as e:  # nobody listening yet (ICMP refused) is normal
                log.debug("send to %s failed: %s", addr, e)
        self.counters["tx_messages"] += 1

    def _reply(self, msg: Any, addr: tuple[str, int]) -> None:
        self._send(msg, [addr])

    def statustext(self, severity: int, text: str) -> None:
        log.info("STATUSTEXT %s", text)
        self.truth.event(time.monotonic(), "statustext", text)
        self._send(self._tx.statustext_encode(severity, text.encode()[:50]))

    def _time_boot_ms(self) -> int:
        return int((time.monotonic() - self.t0_s) * 1000) & 0xFFFFFFFF

    # ---------------------------------------------------------------------------------------
    # Telemetry messages

    def _msg_heartbeat(self) -> Any:
        main, sub = PX4_MODES[self.mode]
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        state = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        return self._tx.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base,
                                         (main << 16) | (sub << 24), state)

    def _msg_attitude(self) -> Any:
        return self._tx.attitude_encode(self._time_boot_ms(), self.roll_rad, self.pitch_rad,
                                        self.yaw_rad, 0.0, 0.0, self.yaw_rate_rad_s)

    def _msg_attitude_quaternion(self) -> Any:
        q = _euler_to_quat(self.roll_rad, self.pitch_rad, self.yaw_rad)
        return self._tx.attitude_quaternion_encode(self._time_boot_ms(), *q, 0.0, 0.0,
                                                   self.yaw_rate_rad_s)

    def _msg_local_position(self) -> Any:
        p, v = self.reported_position_m, self.reported_velocity_m_s
        return self._tx.local_position_ned_encode(self._time_boot_ms(), *p, *v)

    def _msg_odometry(self) -> Any:
        p, v = self.reported_position_m, self.reported_velocity_m_s
        # MAVLink: velocity in the child frame (body FRD); the level-flight approximation
        # rotates by yaw only (roll and pitch stay small).
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        v_body = (c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2])
        q = _euler_to_quat(self.roll_rad, self.pitch_rad, self.yaw_rad)
        cov = [0.0] * 21
        return self._tx.odometry_encode(
            int((time.monotonic() - self.t0_s) * 1e6), M.MAV_FRAME_LOCAL_NED,
            M.MAV_FRAME_BODY_FRD, *p, q, *v_body, 0.0, 0.0, self.yaw_rate_rad_s, cov, cov,
            0, M.MAV_ESTIMATOR_TYPE_NAIVE, 100,
        )

    def _geodetic(self, p: np.ndarray) -> tuple[int, int, int]:
        cfg = self.config
        lat = cfg.home_lat_deg + math.degrees(p[0] / _EARTH_RADIUS_M)
        lon = cfg.home_lon_deg + math.degrees(
            p[1] / (_EARTH_RADIUS_M * math.cos(math.radians(cfg.home_lat_deg))))
        return round(lat * 1e7), round(lon * 1e7), round((cfg.home_alt_m - p[2]) * 1000)

    def _msg_global_position(self) -> Any:
        p, v = self.reported_position_m, self.reported_velocity_m_s
        lat, lon, alt = self._geodetic(p)
        hdg = round(math.degrees(self.yaw_rad) % 360 * 100) % 36000
        return self._tx.global_position_int_encode(
            self._time_boot_ms(), lat, lon, alt, round(-p[2] * 1000),
            round(v[0] * 100), round(v[1] * 100), round(v[2] * 100), hdg)

    def _msg_gps_raw(self) -> Any:
        lat, lon, alt = self._geodetic(self.reported_position_m)
        return self._tx.gps_raw_int_encode(
            int((time.monotonic() - self.t0_s) * 1e6), M.GPS_FIX_TYPE_3D_FIX, lat, lon, alt,
            80, 120, int(np.linalg.norm(self.velocity_m_s[:2]) * 100), 0, 12)

    def _msg_sys_status(self) -> Any:
        return self._tx.sys_status_encode(_SENSORS, _SENSORS, _SENSORS, 150, 16_200, 500, 90,
                                          0, 0, 0, 0, 0, 0)

    def _landed_state(self) -> int:
        if self.landed:
            return M.MAV_LANDED_STATE_ON_GROUND
        if self.mode == "TAKEOFF":
            return M.MAV_LANDED_STATE_TAKEOFF
        if self.mode == "LAND":
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_IN_AIR

    def _msg_extended_sys_state(self) -> Any:
        return self._tx.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, self._landed_state())

    def _msg_home_position(self) -> Any:
        cfg = self.config
        return self._tx.home_position_encode(
            round(cfg.home_lat_deg * 1e7), round(cfg.home_lon_deg * 1e7),
            round(cfg.home_alt_m * 1000), 0.0, 0.0, 0.0, (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0,
            int((time.monotonic() - self.t0_s) * 1e6))

    def _msg_autopilot_version(self) -> Any:
        caps = (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET)
        version = (1 << 24) | (16 << 16) | (0 << 8) | 255  # v1.16.0, official release
        return self._tx.autopilot_version_encode(caps, version, 0, 0, 0, [0] * 8, [0] * 8,
                                                 [0] * 8, 0, 0, 0x6B66726C00000000 | self.config.sysid)

    def _send_due(self, now: float) -> None:
        for msgid, slot in self._streams.items():
            period, due = slot
            if now >= due:
                self._send(self._builders[msgid]())
                slot[1] = due + period if now - due < period else now + period

    def _heartbeat_now(self) -> None:
        """The extra heartbeat on every arm or mode change."""
        self._send(self._msg_heartbeat())
        hb = self._streams.get(M.MAVLINK_MSG_ID_HEARTBEAT)
        if hb is not None:
            hb[1] = time.monotonic() + hb[0]

    # ---------------------------------------------------------------------------------------
    # Receiving
    #
    # Two stamps per datagram. ``t_rx`` is when the mock got round to reading it (user space,
    # time.monotonic()): every behaviour (offboard-loss failsafe, stream freshness, events)
    # runs on it, unchanged. The *arrival* stamp is when it reached the mock's socket, from
    # the kernel (SO_TIMESTAMPNS, moved onto the monotonic clock); it is recorded with each
    # setpoint (``t_kernel_s``) so that a setpoint-interval statistic measures the sender,
    # not the mock's own scheduling on a loaded machine (a real PX4 runs on its own MCU).
    # Where the kernel gives no stamp, the arrival stamp is ``t_rx``.

    def _enable_kernel_stamps(self) -> bool:
        if not sys.platform.startswith("linux") or not _ANCILLARY_BYTES:
            return False
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        except OSError as e:
            log.info("no kernel receive timestamps (%s): setpoints stamped when read", e)
            return False
        self._await_kernel_stamping()
        return True

    def _await_kernel_stamping(self, timeout_s: float = 0.5) -> None:
        """Wait until the kernel really stamps datagrams on arrival. The first socket to ask
        for timestamps turns them on through deferred work (``net_enable_timestamp``); until
        that has run, a datagram is stamped when it is *read* instead. Measured here: 43 of 50
        datagrams sent right after the option was set were stamped 100 ms late, at the read;
        0 of 50 after a 10 ms wait. A probe socket of our own checks it (never the MAVLink
        socket, whose datagrams are someone's)."""
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as rx, \
                socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            rx.bind(("127.0.0.1", 0))
            rx.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
            rx.settimeout(0.05)
            t_end = time.monotonic() + timeout_s
            while time.monotonic() < t_end:
                tx.sendto(b"probe", rx.getsockname())
                time.sleep(0.002)
                try:
                    _data, ancdata, _flags, _addr = rx.recvmsg(16, _ANCILLARY_BYTES)
                except OSError:
                    continue
                t_read_s = time.monotonic()
                stamp_ns = _kernel_stamp_ns(ancdata)
                if stamp_ns is not None and t_read_s - (
                        stamp_ns - self._realtime_minus_monotonic_ns()) / 1e9 > 0.001:
                    return  # stamped on arrival, 2 ms before the read
        log.info("kernel receive timestamps not live after %.1f s: early setpoints may be "
                 "stamped when read", timeout_s)

    def _recv(self, rt_minus_mono_ns: int) -> tuple[bytes, tuple[str, int], float | None]:
        """One datagram, its sender and its kernel arrival time on the monotonic clock."""
        if not self.kernel_rx_stamps:
            data, addr = self._sock.recvfrom(_RECV_BYTES)
            return data, addr, None
        data, ancdata, _flags, addr = self._sock.recvmsg(_RECV_BYTES, _ANCILLARY_BYTES)
        stamp_ns = _kernel_stamp_ns(ancdata)
        if stamp_ns is not None:
            t_s = (stamp_ns - rt_minus_mono_ns) / 1e9
            if 0.0 <= time.monotonic() - t_s <= _MAX_STAMP_AGE_S:
                return data, addr, t_s
        self.counters["rx_unstamped"] += 1
        return data, addr, None

    @staticmethod
    def _realtime_minus_monotonic_ns() -> int:
        """CLOCK_REALTIME - CLOCK_MONOTONIC now, bracketed by two monotonic reads (the tightest
        of three tries: a preemption between the reads would shift every stamp)."""
        best: tuple[int, int] | None = None
        for _ in range(3):
            m0 = time.monotonic_ns()
            r = time.clock_gettime_ns(time.CLOCK_REALTIME)
            m1 = time.monotonic_ns()
            if best is None or m1 - m0 < best[0]:
                best = (m1 - m0, r - (m0 + m1) // 2)
            if m1 - m0 < 20_000:
                break
        assert best is not None
        return best[1]

    def _drain(self) -> None:
        offset_ns = self._realtime_minus_monotonic_ns() if self.kernel_rx_stamps else 0
        for _ in range(_MAX_DATAGRAMS_PER_WAKE):
            try:
                data, addr, t_arrival = self._recv(offset_ns)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:  # e.g. ICMP port unreachable surfaced on Linux
                log.debug("recv: %s", e)
                continue
            if self.drop_all:
                continue
            if self.delay_s > 0.0 or self._rx_delayed:
                # The fault models link latency: it arrives ``delay_s`` after it reached us.
                t0 = time.monotonic() if t_arrival is None else t_arrival
                self._rx_delayed.append((t0 + self.delay_s, data, addr))
                continue
            self._receive(data, addr, t_arrival)

    def _flush_delayed(self, now: float) -> None:
        """Fault ``delay``: release what has waited long enough, in order, both directions."""
        while self._rx_delayed and self._rx_delayed[0][0] <= now:
            t_due, data, addr = self._rx_delayed.popleft()
            self._receive(data, addr, t_due)
        while self._tx_delayed and self._tx_delayed[0][0] <= now:
            _t, buf, dests = self._tx_delayed.popleft()
            self._sendto(buf, dests)

    def _receive(self, data: bytes, addr: tuple[str, int], t_arrival: float | None = None) -> None:
        try:
            msgs = self._rx.parse_buffer(data) or []
        except Exception:  # a malformed datagram must never kill the autopilot
            self.counters["rx_bad"] += 1
            return
        t_rx = time.monotonic()
        with self._lock:
            self._t_arrival_s = t_rx if t_arrival is None else min(t_arrival, t_rx)
            for msg in msgs:
                self._handle(msg, addr, t_rx)

    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        if target_system not in (0, self.config.sysid):
            return False
        return target_component is None or target_component in (0, 1)

    def _handle(self, msg: Any, addr: tuple[str, int], t_rx: float) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.counters["rx_bad"] += 1
            return
        self.counters["rx_messages"] += 1
        handler = _HANDLERS.get(mtype)
        if handler is not None:
            handler(self, msg, addr, t_rx)

    def _on_command_long(self, msg: Any, addr: tuple[str, int], _t: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            self.counters["foreign_messages"] += 1
            return
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(msg, msg.command, p, addr)

    def _on_command_int(self, msg: Any, addr: tuple[str, int], _t: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            self.counters["foreign_messages"] += 1
            return
        p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self._command(msg, msg.command, p, addr)

    def _command(self, msg: Any, command: int, p: tuple, addr: tuple[str, int]) -> None:
        if command in self.ignored:
            log.info("fault: ignoring command %d", command)
            return
        if command in self.nacked:
            result = M.MAV_RESULT_DENIED
            log.info("fault: NACK for command %d", command)
        else:
            fn = self._commands.get(command)
            result = fn(msg, p) if fn is not None else M.MAV_RESULT_UNSUPPORTED
        self._reply(self._tx.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                                msg.get_srcComponent()), addr)
        # Some answers (requested messages) go out after the ACK, as PX4 does.
        pending, self._pending_after_ack = self._pending_after_ack, []
        for m in pending:
            self._reply(m, addr)

    def _on_set_mode(self, msg: Any, _addr: tuple[str, int], _t: float) -> None:
        if not self._for_us(msg.target_system):
            return
        main = (msg.custom_mode >> 16) & 0xFF
        sub = (msg.custom_mode >> 24) & 0xFF
        name = _MODE_BY_PX4.get((main, sub))
        if name is not None:
            self._request_mode(name, "SET_MODE")

    def _on_setpoint(self, msg: Any, _addr: tuple[str, int], t_rx: float) -> None:
        if not self._for_us(msg.target_system):
            self.counters["foreign_messages"] += 1
            return
        self.truth.setpoint((
            t_rx, msg.type_mask, msg.coordinate_frame, msg.x, msg.y, msg.z, msg.vx, msg.vy,
            msg.vz, msg.afx, msg.afy, msg.afz, msg.yaw, msg.yaw_rate, msg.get_srcSystem(),
            msg.get_srcComponent(), self._t_arrival_s,
        ))
        sp = self._parse_setpoint(msg, t_rx)
        if sp is None:
            self.counters["setpoints_rejected"] += 1
            return
        self._setpoint = sp
        self._setpoint_times.append(t_rx)

    def _parse_setpoint(self, msg: Any, t_rx: float) -> _Setpoint | None:
        """PX4's rules: a known local frame; per axis a component counts if its ignore bit is
        clear and its value finite (NaN means "not set"); body frames rotate by the current
        yaw, offset frames are relative to the current position."""
        mask, frame = msg.type_mask, msg.coordinate_frame
        if frame not in _OFFBOARD_FRAMES or mask & _FORCE_SET:
            return None
        raw_p = np.array([msg.x, msg.y, msg.z], dtype=np.float64)
        raw_v = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64)
        pos = np.array([raw_p[i] if not mask & b else np.nan for i, b in enumerate(_IGNORE_POS)])
        vel = np.array([raw_v[i] if not mask & b else np.nan for i, b in enumerate(_IGNORE_VEL)])
        body = frame in (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED)
        if body:
            c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
            rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            pos = rot @ np.nan_to_num(pos, nan=0.0) + np.where(np.isnan(pos), np.nan, 0.0)
            if np.any(np.isnan(vel)) and not np.all(np.isnan(vel[:2])):
                vel = np.where(np.isnan(vel), 0.0, vel)  # a body velocity needs both xy axes
            vel = rot @ vel
        if frame != M.MAV_FRAME_LOCAL_NED:
            pos = pos + self.position_m
        yaw = msg.yaw if not mask & _IGNORE_YAW and math.isfinite(msg.yaw) else math.nan
        yaw_rate = (msg.yaw_rate if not mask & _IGNORE_YAW_RATE and math.isfinite(msg.yaw_rate)
                    else math.nan)
        return _Setpoint(t_rx, pos, vel, float(yaw), float(yaw_rate))

    # --- parameters -------------------------------------------------------------------------
    def _param_value_msg(self, name: str) -> Any:
        value, ptype = self.params[name]
        index = list(self.params).index(name)
        return self._tx.param_value_encode(name.encode(), px.encode_value(value, ptype), ptype,
                                           len(self.params), index)

    def _on_param_request_read(self, msg: Any, addr: tuple[str, int], _t: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        if msg.param_index >= 0:
            names = list(self.params)
            if msg.param_index >= len(names):
                return
            name = names[msg.param_index]
        else:
            name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else \
                msg.param_id.decode(errors="replace").rstrip("\x00")
            if name not in self.params:
                return  # PX4 stays silent for an unknown name; the client times out
        self._reply(self._param_value_msg(name), addr)

    def _on_param_request_list(self, msg: Any, addr: tuple[str, int], _t: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        for name in self.params:
            self._reply(self._param_value_msg(name), addr)

    def _on_param_set(self, msg: Any, addr: tuple[str, int], _t: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            return
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else \
            msg.param_id.decode(errors="replace").rstrip("\x00")
        stored = self.params.get(name)
        if stored is None:
            log.info("PARAM_SET %s: unknown parameter, no reply", name)
            return
        if msg.param_type != stored[1]:
            # PX4 refuses a set whose type differs from the stored one, silently.
            log.info("PARAM_SET %s: type %d != stored %d, refused", name, msg.param_type, stored[1])
            return
        try:
            value = px.check_value(name, px.decode_value(msg.param_value, stored[1]), stored[1])
        except px.ParamsError as e:
            log.info("PARAM_SET refused: %s", e)
            return
        self.params[name] = (value, stored[1])
        self._apply_params()
        self._reply(self._param_value_msg(name), addr)

    def _apply_params(self) -> None:
        """Speed/acceleration limits follow the parameters, as on PX4."""
        self.vehicle.base = VehicleParams().with_limits_from_params(px.values(self.params))
        self.vehicle._acc_max[:] = self.vehicle.base.acc_max_h_m_s2

    # --- time -------------------------------------------------------------------------------
    def _on_timesync(self, msg: Any, addr: tuple[str, int], _t: float) -> None:
        if msg.tc1 == 0:
            self._reply(self._tx.timesync_encode(time.monotonic_ns(), msg.ts1), addr)

    def _on_ping(self, msg: Any, addr: tuple[str, int], _t: float) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            self._reply(self._tx.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                             msg.get_srcComponent()), addr)

    # ---------------------------------------------------------------------------------------
    # Commands

    def _setpoints_fresh(self, now: float | None = None) -> bool:
        now = time.monotonic() if now is None else now
        # PX4 judges the stream by the age of the latest setpoint (a >2 Hz stream keeps it under
        # 0.5 s); one fresh setpoint is enough, which is why MAVSDK's set_*() then start() works.
        ts = self._setpoint_times
        return bool(ts) and now - ts[-1] <= _SETPOINT_STREAM_S

    def _cmd_arm_disarm(self, _msg: Any, p: tuple) -> int:
        if p[0] >= 0.5:
            if self.armed:
                return M.MAV_RESULT_ACCEPTED
            if self.mode == "OFFBOARD" and not self._setpoints_fresh():
                self.statustext(M.MAV_SEVERITY_CRITICAL, "Arming denied: offboard signal lost")
                return M.MAV_RESULT_DENIED
            self._set_armed(True, "command")
            return M.MAV_RESULT_ACCEPTED
        if not self.armed:
            return M.MAV_RESULT_ACCEPTED
        if not self.landed and round(p[1]) != FORCE_DISARM_MAGIC:
            self.statustext(M.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return M.MAV_RESULT_DENIED
        self._set_armed(False, "command")
        return M.MAV_RESULT_ACCEPTED

    def _cmd_takeoff(self, _msg: Any, p: tuple) -> int:
        if not self.armed:
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        alt = self.param("MIS_TAKEOFF_ALT", 2.5)
        if math.isfinite(p[6]) and p[6] - self.config.home_alt_m > 0.5:
            alt = p[6] - self.config.home_alt_m  # param7 is AMSL
        pos = self.position_m
        self._takeoff_target_m = np.array([pos[0], pos[1], min(-alt, pos[2])])
        self._set_mode("TAKEOFF", "command")
        return M.MAV_RESULT_ACCEPTED

    def _cmd_land(self, _msg: Any, _p: tuple) -> int:
        self._set_mode("LAND", "command")
        return M.MAV_RESULT_ACCEPTED

    def _cmd_rtl(self, _msg: Any, _p: tuple) -> int:
        self._set_mode("RTL", "command")
        return M.MAV_RESULT_ACCEPTED

    def _cmd_set_mode(self, _msg: Any, p: tuple) -> int:
        if not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return M.MAV_RESULT_UNSUPPORTED
        name = _MODE_BY_PX4.get((int(p[1]), int(p[2])))
        if name is None:
            return M.MAV_RESULT_UNSUPPORTED
        return self._request_mode(name, "command")

    def _request_mode(self, name: str, reason: str) -> int:
        if name == "OFFBOARD" and not self._setpoints_fresh():
            self.statustext(M.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not possible")
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        if name == "TAKEOFF":
            if not self.armed:
                return M.MAV_RESULT_TEMPORARILY_REJECTED
            pos = self.position_m
            self._takeoff_target_m = np.array(
                [pos[0], pos[1], min(-self.param("MIS_TAKEOFF_ALT", 2.5), pos[2])])
        self._set_mode(name, reason)
        return M.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, _msg: Any, p: tuple) -> int:
        builder = self._builders.get(int(p[0]))
        if builder is None:
            return M.MAV_RESULT_DENIED
        self._pending_after_ack = [builder()]
        return M.MAV_RESULT_ACCEPTED

    def _cmd_request_capabilities(self, _msg: Any, _p: tuple) -> int:
        self._pending_after_ack = [self._msg_autopilot_version()]
        return M.MAV_RESULT_ACCEPTED

    def _cmd_set_message_interval(self, _msg: Any, p: tuple) -> int:
        msgid, interval_us = int(p[0]), p[1]
        if msgid not in self._builders:
            return M.MAV_RESULT_DENIED
        if interval_us < 0:
            self._streams.pop(msgid, None)
            return M.MAV_RESULT_ACCEPTED
        if interval_us == 0:
            hz = DEFAULT_STREAM_RATES_HZ.get(msgid, 0.0)
            if hz <= 0:
                self._streams.pop(msgid, None)
                return M.MAV_RESULT_ACCEPTED
            period = 1.0 / hz
        else:
            period = max(interval_us * 1e-6, 1.0 / MAX_STREAM_RATE_HZ)
        self._streams[msgid] = [period, time.monotonic()]
        return M.MAV_RESULT_ACCEPTED

    # ---------------------------------------------------------------------------------------
    # Mode and arming state

    def _set_mode(self, name: str, reason: str) -> None:
        if name not in PX4_MODES:
            raise ValueError(f"mode: must be one of {sorted(PX4_MODES)}, got {name!r}")
        old = self.mode
        if name in ("HOLD", "POSCTL"):
            self._hold_target_m = self.position_m + self.velocity_m_s * _HOLD_LOOKAHEAD_S
            if self.landed:
                self._hold_target_m = self.position_m
        if name == "LAND":
            self._hold_target_m = self.position_m
        self._yaw_target_rad = self.yaw_rad
        self._failsafe_latched = False
        self._fallback_rtl_at_s = None
        self.mode = name
        if old != name:
            log.info("mode %s -> %s (%s)", old, name, reason)
            self.truth.mode_change(time.monotonic(), old, name, reason)
        self._heartbeat_now()

    def _set_armed(self, armed: bool, reason: str) -> None:
        if armed == self.armed:
            return
        self.armed = armed
        now = time.monotonic()
        if armed:
            self._t_armed_s = now
            self._took_off_since_arm = False
        else:
            self._fall_vel_m_s = self.vehicle.vel_m_s[0].copy()
        log.info("%s (%s)", "armed" if armed else "disarmed", reason)
        self.truth.event(now, "armed" if armed else "disarmed", reason)
        self._heartbeat_now()

    # ---------------------------------------------------------------------------------------
    # Physics and controllers

    def _limits(self) -> tuple[float, float, float]:
        return (self.param("MPC_XY_VEL_MAX", 12.0), self.param("MPC_Z_VEL_MAX_UP", 3.0),
                self.param("MPC_Z_VEL_MAX_DN", 1.5))

    def _goto(self, target_m: np.ndarray, xy_max_m_s: float | None = None,
              up_max_m_s: float | None = None) -> np.ndarray:
        """A P position loop, clamped to the auto-mode speeds."""
        e = target_m - self.position_m
        v = np.array([_KP_XY_1_S * e[0], _KP_XY_1_S * e[1], _KP_Z_1_S * e[2]])
        xy_lim, up_lim, dn_lim = self._limits()
        xy = self.param("MPC_XY_CRUISE", 5.0) if xy_max_m_s is None else xy_max_m_s
        up = up_lim if up_max_m_s is None else up_max_m_s
        return _clamp_velocity(v, min(xy, xy_lim), up, dn_lim)

    def _offboard_command(self) -> np.ndarray:
        sp = self._setpoint
        if sp is None:
            return np.zeros(3)
        pos_used = ~np.isnan(sp.pos_m)
        vel_used = ~np.isnan(sp.vel_m_s)
        cmd = np.zeros(3)
        if np.any(pos_used):
            target = np.where(pos_used, sp.pos_m, self.position_m)
            cmd = np.where(pos_used, self._goto(target, xy_max_m_s=math.inf), 0.0)
        cmd = cmd + np.where(vel_used, np.nan_to_num(sp.vel_m_s), 0.0)
        if not math.isnan(sp.yaw_rad):
            self._yaw_target_rad = sp.yaw_rad
        return cmd

    def _yaw_step(self, dt_s: float) -> None:
        max_rate = math.radians(self.param("MPC_YAWRAUTO_MAX", 45.0))
        sp = self._setpoint
        if self.mode == "OFFBOARD" and sp is not None and math.isnan(sp.yaw_rad) \
                and not math.isnan(sp.yaw_rate_rad_s):
            rate = sp.yaw_rate_rad_s
            self._yaw_target_rad = self.yaw_rad
        else:
            rate = _KP_YAW_1_S * _wrap_pi(self._yaw_target_rad - self.yaw_rad)
        rate = min(max(rate, -max_rate), max_rate) if not self.landed else 0.0
        self.yaw_rate_rad_s = rate
        self.yaw_rad = _wrap_pi(self.yaw_rad + rate * dt_s)

    def _mode_command(self) -> np.ndarray:
        """The velocity command (NED) the current mode asks of the velocity controller."""
        m = self.mode
        if m == "OFFBOARD":
            return self._offboard_command()
        if m == "TAKEOFF":
            cmd = self._goto(self._takeoff_target_m, up_max_m_s=self.param("MPC_TKO_SPEED", 1.5))
            if abs(self.position_m[2] - self._takeoff_target_m[2]) < _TAKEOFF_DONE_M:
                self._set_mode("HOLD", "takeoff complete")
                self._hold_target_m = self._takeoff_target_m.copy()
            return cmd
        if m == "LAND":
            cmd = self._goto(np.array([*self._hold_target_m[:2], self.position_m[2]]))
            cmd[2] = self.param("MPC_LAND_SPEED", 0.7)
            return cmd
        if m == "RTL":
            return self._rtl_command()
        return np.zeros(3) if self.landed else self._goto(self._hold_target_m)

    def _rtl_command(self) -> np.ndarray:
        pos = self.position_m
        alt = max(self.param("RTL_RETURN_ALT", 5.0), -pos[2])
        if math.hypot(pos[0], pos[1]) > 0.3:
            if -pos[2] < alt - 0.3 and math.hypot(pos[0], pos[1]) > 1.0:
                return self._goto(np.array([pos[0], pos[1], -alt]))
            return self._goto(np.array([0.0, 0.0, -alt]))
        cmd = self._goto(np.array([0.0, 0.0, pos[2]]))
        cmd[2] = self.param("MPC_LAND_SPEED", 0.7)
        return cmd

    def _tick(self, t_s: float) -> None:
        dt = self._dt_s
        self.sim_t_s = t_s
        self._failsafes(t_s)
        if self.armed:
            cmd = self._mode_command()
            if self.landed and cmd[2] < _TAKEOFF_CLIMB_CMD_M_S:
                self.landed = False
                self._took_off_since_arm = True
            if not self.landed:
                self.vehicle.step(cmd[None, :])
            self._yaw_step(dt)
        elif not self.landed:
            # Disarmed in the air: motors off, the vehicle falls.
            self._fall_vel_m_s[2] += GRAVITY_M_S2 * dt
            self.vehicle.pos_m[0] += self._fall_vel_m_s * dt
        self.drift_offset_m += self.drift_m_s * dt
        self._ground_contact(t_s)
        self._attitude(dt)
        self.truth.step(t_s, self.position_m, flying=not self.landed)
        if t_s >= self._next_traj_s:
            self.truth.sample(t_s, self.position_m, self.velocity_m_s, self.yaw_rad, self.mode,
                              self.armed)
            self._next_traj_s = t_s + 1.0 / self.config.trajectory_rate_hz - 1e-6
        self._send_due(t_s)

    def _ground_contact(self, t_s: float) -> None:
        pos = self.vehicle.pos_m[0]
        # Touchdown: below the ground, or on it and not climbing (the dead time keeps a vehicle
        # that is lifting off at z = 0 for a few steps: that is not a landing).
        if self.landed or pos[2] < 0.0 or (pos[2] == 0.0 and self.vehicle.vel_m_s[0, 2] <= 0.0):
            return
        pos[2] = 0.0
        self.vehicle.reset(np.ones(1, dtype=bool), pos[None, :].copy())
        self._fall_vel_m_s = np.zeros(3)
        self.landed = True
        self._t_landed_s = t_s
        self.truth.event(t_s, "touchdown", f"at {np.round(pos, 2).tolist()}")

    def _attitude(self, dt_s: float) -> None:
        v = self.velocity_m_s
        acc = (v - self._prev_vel_m_s) / dt_s
        self._prev_vel_m_s = v
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        a_fwd, a_right = c * acc[0] + s * acc[1], -s * acc[0] + c * acc[1]
        # Tilt to produce the horizontal acceleration, low-passed (~50 ms) as a real airframe.
        k = min(1.0, dt_s / 0.05)
        self.pitch_rad += k * (-math.atan2(a_fwd, GRAVITY_M_S2) - self.pitch_rad)
        self.roll_rad += k * (math.atan2(a_right, GRAVITY_M_S2) - self.roll_rad)

    # --- failsafes --------------------------------------------------------------------------
    def _failsafes(self, t_s: float) -> None:
        if self.mode == "OFFBOARD" and not self._failsafe_latched:
            sp_t = self._setpoint_times[-1] if self._setpoint_times else -math.inf
            if t_s - sp_t > self.param("COM_OF_LOSS_T", 1.0):
                self._offboard_loss()
        if self.armed and self.landed:
            if self._took_off_since_arm:
                limit = self.param("COM_DISARM_LAND", 2.0)
                if limit > 0 and t_s - self._t_landed_s > limit:
                    self._set_armed(False, "auto disarm after landing")
            else:
                limit = self.param("COM_DISARM_PRFLT", 10.0)
                if limit > 0 and t_s - self._t_armed_s > limit:
                    self._set_armed(False, "auto disarm: no takeoff")
        if self._fallback_rtl_at_s is not None and t_s >= self._fallback_rtl_at_s:
            self._set_mode("RTL", "failsafe: offboard loss, no RC fallback")
        if self.armed and not self.landed:
            self._geofence()

    def _offboard_loss(self) -> None:
        action = int(self.param("COM_OBL_RC_ACT", 0))
        mode = {0: "HOLD", 1: "HOLD", 2: "HOLD", 3: "RTL", 4: "LAND", 5: "HOLD"}.get(action)
        self.statustext(M.MAV_SEVERITY_CRITICAL, "Failsafe: offboard signal lost")
        self.truth.event(time.monotonic(), "failsafe", f"offboard loss, COM_OBL_RC_ACT={action}")
        if mode is not None:
            self._set_mode(mode, "failsafe: offboard loss")
            if action in (0, 1, 2):  # the RC-based modes: no RC, so hold and then return
                self._fallback_rtl_at_s = time.monotonic() + NO_RC_FALLBACK_DELAY_S
        else:  # 6 terminate, 7 disarm
            self._set_armed(False, "failsafe: offboard loss")
            self._set_mode("HOLD", "failsafe: offboard loss")
        self._failsafe_latched = True

    def _geofence(self) -> None:
        pos = self.position_m
        hor_max = self.param("GF_MAX_HOR_DIST", 0.0)
        ver_max = self.param("GF_MAX_VER_DIST", 0.0)
        breach = (hor_max > 0 and math.hypot(pos[0], pos[1]) > hor_max) or \
            (ver_max > 0 and -pos[2] > ver_max)
        if breach and not self._fence_breached:
            action = int(self.param("GF_ACTION", 0))
            self.truth.event(time.monotonic(), "geofence", f"breach at {np.round(pos, 2).tolist()}")
            if action >= 1:
                self.statustext(M.MAV_SEVERITY_CRITICAL, "Geofence exceeded")
            mode = {2: "HOLD", 3: "RTL", 5: "LAND"}.get(action)
            if mode is not None:
                self._set_mode(mode, "failsafe: geofence")
            elif action == 4:
                self._set_armed(False, "failsafe: geofence terminate")
        self._fence_breached = breach

    # ---------------------------------------------------------------------------------------
    # Control interface (called from the control server's threads)

    def status(self) -> dict[str, Any]:
        with self._lock:
            sp_age = (time.monotonic() - self._setpoint_times[-1]) if self._setpoint_times else None
            return {
                "mode": self.mode, "armed": self.armed, "landed": self.landed,
                "position_m": self.position_m.tolist(), "velocity_m_s": self.velocity_m_s.tolist(),
                "reported_position_m": self.reported_position_m.tolist(),
                "yaw_rad": self.yaw_rad, "time_s": time.monotonic(), "t0_s": self.t0_s,
                "last_setpoint_age_s": sp_age, "setpoints_received": self.truth.setpoints_total,
                "faults": {"drop_all": self.drop_all, "drop_heartbeats": self.drop_heartbeats,
                           "delay_s": self.delay_s,
                           "nack": sorted(self.nacked), "ignore": sorted(self.ignored),
                           "drift_m_s": self.drift_m_s.tolist()},
                "counters": dict(self.counters), "mavlink_port": self.mavlink_port,
                "kernel_rx_stamps": self.kernel_rx_stamps,
            }

    def control(self, cmd: str, args: dict[str, Any]) -> Any:
        """One control request (the JSON-lines server's dispatcher); raises ValueError on a bad
        command or argument, naming it."""
        fn = _CONTROL.get(cmd)
        if fn is None:
            raise ValueError(f"cmd: unknown command {cmd!r}, expected one of {sorted(_CONTROL)}")
        with self._lock:
            return fn(self, **args)

    def _c_status(self) -> dict[str, Any]:
        return self.status()

    def _c_drop_all(self, on: bool) -> None:
        self.drop_all = bool(on)

    def _c_delay(self, seconds: float) -> None:
        s = float(seconds)
        if not 0.0 <= s <= 10.0:
            raise ValueError(f"seconds: delay must be in [0, 10], got {seconds!r}")
        self.delay_s = s

    def _c_drop_heartbeats(self, on: bool) -> None:
        self.drop_heartbeats = bool(on)

    def _c_nack(self, command_id: int, on: bool) -> None:
        (self.nacked.add if on else self.nacked.discard)(int(command_id))

    def _c_ignore(self, command_id: int, on: bool) -> None:
        (self.ignored.add if on else self.ignored.discard)(int(command_id))

    def _c_set_mode(self, name: str) -> None:
        if name not in PX4_MODES:
            raise ValueError(f"name: mode must be one of {sorted(PX4_MODES)}, got {name!r}")
        self._set_mode(name, "operator")

    def _c_set_param(self, name: str, value: float) -> Any:
        stored = self.params.get(name)
        if stored is None:
            raise ValueError(f"name: unknown parameter {name!r}")
        self.params[name] = (px.check_value(name, value, stored[1]), stored[1])
        self._apply_params()
        self._send(self._param_value_msg(name))  # PX4 announces a changed value on every link
        return self.params[name][0]

    def _c_drift(self, vel_m_s: list[float]) -> None:
        """The estimate drifts at ``vel_m_s``: telemetry reports a position moving away from
        the truth (which the ground truth keeps); zero stops the drift, the offset stays."""
        v = np.asarray(vel_m_s, dtype=np.float64).reshape(-1)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise ValueError(f"vel_m_s: need 3 finite numbers, got {vel_m_s!r}")
        self.drift_m_s = v

    def _c_camera_blackout(self, on: bool) -> None:
        if self.camera_streamer is not None:
            self.camera_streamer.blackout = bool(on)

    def _c_camera_garble(self, on: bool) -> None:
        if self.camera_streamer is not None:
            self.camera_streamer.garble = bool(on)

    def _c_setpoints(self, since_s: float | None = None) -> list[dict[str, Any]]:
        return self.truth.setpoint_dicts(since_s)

    def _c_trajectory(self, since_s: float | None = None) -> list[dict[str, Any]]:
        return self.truth.trajectory_dicts(since_s)

    def _c_ground_truth(self) -> dict[str, Any]:
        return self.truth.summary(self._summary_extra())

    def _c_reset(self, position_m: list[float] | None = None, hovering: bool = False) -> None:
        """Back to boot: disarmed on the ground at ``position_m`` (default home), Hold, faults
        cleared, the boot parameters restored; ``hovering=True`` puts it armed in Hold at
        ``position_m`` instead (fast tests). The ground-truth history is kept."""
        self.drop_all = self.drop_heartbeats = False
        self.delay_s = 0.0
        self.nacked.clear()
        self.ignored.clear()
        self.drift_m_s = np.zeros(3)
        self.drift_offset_m = np.zeros(3)
        self.params = dict(self._boot_params)
        self._reset_state(np.zeros(3) if position_m is None else np.asarray(position_m))
        if hovering and not self.landed:
            self.armed = True
            self._t_armed_s = time.monotonic()
            self._took_off_since_arm = True
        if self.camera_streamer is not None:
            self.camera_streamer.blackout = self.camera_streamer.garble = False
        self.truth.event(time.monotonic(), "reset", "control interface")
        self._heartbeat_now()

    def _c_shutdown(self) -> None:
        self._stop.set()

    def pose(self) -> tuple[np.ndarray, float]:
        """Position and yaw, for the camera streamer."""
        with self._lock:
            return self.position_m, self.yaw_rad


_HANDLERS: dict[str, Callable[[MockPX4, Any, tuple[str, int], float], None]] = {
    "COMMAND_LONG": MockPX4._on_command_long,
    "COMMAND_INT": MockPX4._on_command_int,
    "SET_MODE": MockPX4._on_set_mode,
    "SET_POSITION_TARGET_LOCAL_NED": MockPX4._on_setpoint,
    "PARAM_REQUEST_READ": MockPX4._on_param_request_read,
    "PARAM_REQUEST_LIST": MockPX4._on_param_request_list,
    "PARAM_SET": MockPX4._on_param_set,
    "TIMESYNC": MockPX4._on_timesync,
    "PING": MockPX4._on_ping,
}

_CONTROL: dict[str, Callable[..., Any]] = {
    name[3:]: getattr(MockPX4, name) for name in dir(MockPX4) if name.startswith("_c_")
}


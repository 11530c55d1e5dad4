"""The mock's telemetry: MAVLink message builders, the stream table and the sending side.

- HEARTBEAT at a constant 1 Hz from ``sysid``/compid 1 as a PX4 quadrotor, ``custom_mode =
  main << 16 | sub << 24``. Nothing else sends one: PX4's HEARTBEAT stream is never sped up
  (``src/modules/mavlink/mavlink_main.cpp``), so a client sees a mode or arm change up to 1 s
  late.
- The streams at PX4's "onboard" rates (``DEFAULT_STREAM_RATES_HZ``), changed by
  SET_MESSAGE_INTERVAL (interval 0: back to the default, < 0: off) up to
  ``MAX_STREAM_RATE_HZ``; a stream that falls behind skips ahead rather than bursting.
- REQUEST_MESSAGE and REQUEST_AUTOPILOT_CAPABILITIES answer *after* the COMMAND_ACK, as PX4
  does (``after_ack``).
- SYS_STATUS as PX4's stream composes it (``src/modules/mavlink/streams/SYS_STATUS.hpp``):
  health is set for every component PX4 reports that has no error, present or not (no RC is
  the one error); enabled is present or unhealthy; PREARM_CHECK only in health (what
  MAVSDK's ``health.is_armable`` reads). PX4 reports no geofence bit and sends no
  FENCE_STATUS, so neither does the mock (a ground station that reads a clear GEOFENCE health
  bit as a breach, as MAVProxy's fence module does, says so for a real PX4 too).
- EXTENDED_SYS_STATE's landed state is the land detector's (``sitl.land_detector``).
- HOME_POSITION is the commander's home, set again at arming and take-off.
- ODOMETRY's velocity is in the child frame (body FRD), rotated by yaw only (the level-flight
  approximation: roll and pitch stay small).
- GLOBAL_POSITION_INT, GPS_RAW_INT and HOME_POSITION come from a fixed origin latitude,
  longitude and altitude (``MockConfig.home_*``, the boot home) with a flat-earth
  approximation; the local NED frame is the course frame, its origin there;
  GLOBAL_POSITION_INT's relative altitude is above the current home.
- Position and velocity are the *reported* ones (the ``drift`` fault moves them).
- The ``drop_heartbeats`` fault drops only heartbeats; ``Link.drop_all`` drops everything
  before it is packed (so the sequence numbers do not advance).
- TIMESYNC (tc1 = 0) and PING (to all) are answered.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from sitl.clock import Clock
from sitl.commander import PX4_MODES, Commander
from sitl.flight_model import FlightModel
from sitl.ground_truth import GroundTruth
from sitl.link import Addr, Link

if TYPE_CHECKING:
    from sitl.mock_px4 import MockConfig

log = logging.getLogger(__name__)

M = mavlink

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

#: Earth radius for the flat-earth local <-> geodetic conversion.
_EARTH_RADIUS_M = 6_371_000.0
_STATUSTEXT_BYTES = 50

# The components PX4's SYS_STATUS stream reports (SYS_STATUS.hpp's fillOutComponent calls):
# health is set for each one without an error, whether present or not.
SYS_STATUS_REPORTED = (
    M.MAV_SYS_STATUS_SENSOR_BATTERY | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | M.MAV_SYS_STATUS_RECOVERY_SYSTEM | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
    | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_AHRS
    | M.MAV_SYS_STATUS_LOGGING | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
)
# What PX4 SIH reports present (docs/sitl.md has the run): IMU, mag, baro, GPS, local position,
# motors, battery, logger; no RC, airspeed sensor or parachute.
SYS_STATUS_PRESENT = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_SENSOR_BATTERY
    | M.MAV_SYS_STATUS_LOGGING
)
# The one component with an error: RC is required (for the manual modes) and there is none.
SYS_STATUS_ERRORS = M.MAV_SYS_STATUS_SENSOR_RC_RECEIVER


def euler_to_quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


class Telemetry:
    """Builds and sends what the autopilot reports; implements ``commander.Announcer``."""

    def __init__(self, config: MockConfig, tx: mavlink.MAVLink, flight: FlightModel,
                 commander: Callable[[], Commander], truth: GroundTruth, link: Link,
                 lock: threading.RLock, clock: Clock, t0_s: float) -> None:
        self.config = config
        self.tx = tx  # the mock's one encoder: one sequence number across all its messages
        self.flight = flight
        self.commander = commander  # a callable: the commander is built after the telemetry
        self.truth = truth
        self.link = link
        self.lock = lock
        self.clock = clock
        self.t0_s = t0_s
        self.drop_heartbeats = False  # fault
        self.after_ack: list[Any] = []  # answers that follow the next COMMAND_ACK
        self.streams: dict[int, list[float]] = {}  # msgid -> [period_s, next_due_s]
        self.builders: dict[int, Callable[[], Any]] = {
            M.MAVLINK_MSG_ID_HEARTBEAT: self.msg_heartbeat,
            M.MAVLINK_MSG_ID_ATTITUDE: self._msg_attitude,
            M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._msg_attitude_quaternion,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._msg_local_position,
            M.MAVLINK_MSG_ID_ODOMETRY: self._msg_odometry,
            M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._msg_global_position,
            M.MAVLINK_MSG_ID_SYS_STATUS: self._msg_sys_status,
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._msg_extended_sys_state,
            M.MAVLINK_MSG_ID_GPS_RAW_INT: self._msg_gps_raw,
            M.MAVLINK_MSG_ID_HOME_POSITION: self._msg_home_position,
            M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self.msg_autopilot_version,
        }

    def reset_streams(self, now_s: float) -> None:
        """The configured rates, all due now."""
        rates = dict(DEFAULT_STREAM_RATES_HZ)
        rates[M.MAVLINK_MSG_ID_ATTITUDE] = self.config.attitude_rate_hz
        rates.update(self.config.stream_rates_hz)
        self.streams = {msgid: [1.0 / min(hz, MAX_STREAM_RATE_HZ), now_s]
                        for msgid, hz in rates.items() if hz > 0}

    # --- sending ------------------------------------------------------------------------
    def send(self, msg: Any, dests: list[Addr] | None = None) -> None:
        if self.link.drop_all:
            return
        if self.drop_heartbeats and msg.get_msgId() == M.MAVLINK_MSG_ID_HEARTBEAT:
            return
        with self.lock:
            buf = msg.pack(self.tx)
            self.tx.seq = (self.tx.seq + 1) % 256
        self.link.send(buf, dests)

    def reply(self, msg: Any, addr: Addr) -> None:
        self.send(msg, [addr])

    def send_due(self, now_s: float) -> None:
        for msgid, slot in self.streams.items():
            period, due = slot
            if now_s >= due:
                self.send(self.builders[msgid]())
                slot[1] = due + period if now_s - due < period else now_s + period

    def mode(self) -> str:
        return self.commander().mode

    def statustext(self, severity: int, text: str, now_s: float) -> None:
        log.info("STATUSTEXT %s", text)
        self.truth.event(now_s, "statustext", text)
        self.send(self.tx.statustext_encode(severity, text.encode()[:_STATUSTEXT_BYTES]))

    # --- commands ---------------------------------------------------------------------------
    def commands(self) -> dict[int, Callable[[tuple, float], int]]:
        return {
            M.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
            M.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_request_capabilities,
        }

    def _cmd_request_message(self, p: tuple, _now_s: float) -> int:
        builder = self.builders.get(int(p[0]))
        if builder is None:
            return M.MAV_RESULT_DENIED
        self.after_ack = [builder()]
        return M.MAV_RESULT_ACCEPTED

    def _cmd_request_capabilities(self, _p: tuple, _now_s: float) -> int:
        self.after_ack = [self.msg_autopilot_version()]
        return M.MAV_RESULT_ACCEPTED

    def _cmd_set_message_interval(self, p: tuple, now_s: float) -> int:
        msgid, interval_us = int(p[0]), p[1]
        if msgid not in self.builders:
            return M.MAV_RESULT_DENIED
        if interval_us < 0:
            self.streams.pop(msgid, None)
            return M.MAV_RESULT_ACCEPTED
        if interval_us == 0:
            hz = DEFAULT_STREAM_RATES_HZ.get(msgid, 0.0)
            if hz <= 0:
                self.streams.pop(msgid, None)
                return M.MAV_RESULT_ACCEPTED
            period = 1.0 / hz
        else:
            period = max(interval_us * 1e-6, 1.0 / MAX_STREAM_RATE_HZ)
        self.streams[msgid] = [period, now_s]
        return M.MAV_RESULT_ACCEPTED

    def timesync(self, msg: Any, addr: Addr) -> None:
        if msg.tc1 == 0:
            self.reply(self.tx.timesync_encode(round(self.clock() * 1e9), msg.ts1), addr)

    def ping(self, msg: Any, addr: Addr) -> None:
        if msg.target_system == 0 and msg.target_component == 0:
            self.reply(self.tx.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(),
                                           msg.get_srcComponent()), addr)

    # --- messages ---------------------------------------------------------------------------
    def _time_boot_ms(self) -> int:
        return int((self.clock() - self.t0_s) * 1000) & 0xFFFFFFFF

    def _time_usec(self) -> int:
        return int((self.clock() - self.t0_s) * 1e6)

    def msg_heartbeat(self) -> Any:
        main, sub = PX4_MODES[self.mode()]
        base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.flight.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        state = M.MAV_STATE_ACTIVE if self.flight.armed else M.MAV_STATE_STANDBY
        return self.tx.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base,
                                        (main << 16) | (sub << 24), state)

    def _msg_attitude(self) -> Any:
        f = self.flight
        return self.tx.attitude_encode(self._time_boot_ms(), f.roll_rad, f.pitch_rad,
                                       f.yaw_rad, 0.0, 0.0, f.yaw_rate_rad_s)

    def _msg_attitude_quaternion(self) -> Any:
        f = self.flight
        q = euler_to_quat(f.roll_rad, f.pitch_rad, f.yaw_rad)
        return self.tx.attitude_quaternion_encode(self._time_boot_ms(), *q, 0.0, 0.0,
                                                  f.yaw_rate_rad_s)

    def _msg_local_position(self) -> Any:
        p, v = self.flight.reported_position_m, self.flight.reported_velocity_m_s
        return self.tx.local_position_ned_encode(self._time_boot_ms(), *p, *v)

    def _msg_odometry(self) -> Any:
        f = self.flight
        p, v = f.reported_position_m, f.reported_velocity_m_s
        c, s = math.cos(f.yaw_rad), math.sin(f.yaw_rad)
        v_body = (c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2])
        q = euler_to_quat(f.roll_rad, f.pitch_rad, f.yaw_rad)
        cov = [0.0] * 21
        return self.tx.odometry_encode(
            self._time_usec(), M.MAV_FRAME_LOCAL_NED,
            M.MAV_FRAME_BODY_FRD, *p, q, *v_body, 0.0, 0.0, f.yaw_rate_rad_s, cov, cov,
            0, M.MAV_ESTIMATOR_TYPE_NAIVE, 100,
        )

    def _geodetic(self, p: np.ndarray) -> tuple[int, int, int]:
        cfg = self.config
        lat = cfg.home_lat_deg + math.degrees(p[0] / _EARTH_RADIUS_M)
        lon = cfg.home_lon_deg + math.degrees(
            p[1] / (_EARTH_RADIUS_M * math.cos(math.radians(cfg.home_lat_deg))))
        return round(lat * 1e7), round(lon * 1e7), round((cfg.home_alt_m - p[2]) * 1000)

    def _msg_global_position(self) -> Any:
        p, v = self.flight.reported_position_m, self.flight.reported_velocity_m_s
        lat, lon, alt = self._geodetic(p)
        hdg = round(math.degrees(self.flight.yaw_rad) % 360 * 100) % 36000
        rel_alt_m = self.commander().home_m[2] - p[2]
        return self.tx.global_position_int_encode(
            self._time_boot_ms(), lat, lon, alt, round(rel_alt_m * 1000),
            round(v[0] * 100), round(v[1] * 100), round(v[2] * 100), hdg)

    def _msg_gps_raw(self) -> Any:
        lat, lon, alt = self._geodetic(self.flight.reported_position_m)
        return self.tx.gps_raw_int_encode(
            self._time_usec(), M.GPS_FIX_TYPE_3D_FIX, lat, lon, alt,
            80, 120, int(np.linalg.norm(self.flight.velocity_m_s[:2]) * 100), 0, 12)

    def _msg_sys_status(self) -> Any:
        present = SYS_STATUS_PRESENT
        health = (SYS_STATUS_REPORTED & ~SYS_STATUS_ERRORS) | M.MAV_SYS_STATUS_PREARM_CHECK
        enabled = present | (SYS_STATUS_REPORTED & ~health)  # present, or required but bad
        return self.tx.sys_status_encode(present, enabled, health, 150, 16_200, 500, 90,
                                         0, 0, 0, 0, 0, 0)

    def _landed_state(self) -> int:
        if self.commander().landed:
            return M.MAV_LANDED_STATE_ON_GROUND
        mode = self.mode()
        if mode == "TAKEOFF":
            return M.MAV_LANDED_STATE_TAKEOFF
        if mode == "LAND":
            return M.MAV_LANDED_STATE_LANDING
        return M.MAV_LANDED_STATE_IN_AIR

    def _msg_extended_sys_state(self) -> Any:
        return self.tx.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, self._landed_state())

    def _msg_home_position(self) -> Any:
        home = self.commander().home_m
        lat, lon, alt = self._geodetic(home)
        return self.tx.home_position_encode(
            lat, lon, alt, *(float(x) for x in home), (1.0, 0.0, 0.0, 0.0), 0.0, 0.0, 0.0,
            self._time_usec())

    def msg_autopilot_version(self) -> Any:
        caps = (M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET)
        version = (1 << 24) | (16 << 16) | (0 << 8) | 255  # v1.16.0, official release
        return self.tx.autopilot_version_encode(caps, version, 0, 0, 0, [0] * 8, [0] * 8,
                                                [0] * 8, 0, 0, 0x6B66726C00000000 | self.config.sysid)

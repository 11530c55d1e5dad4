"""The vehicle's latest state as the daemon knows it, fed by one synchronous ``on_*`` call per
telemetry sample.

The daemon runs one task per MAVSDK stream (``Vehicle.positions``, ``attitudes``,
``flight_modes``, ``armed_states``, ``home_positions``, ``odometry_stamps``,
``connection_states``); each task only
forwards its samples here, so everything the daemon decides from telemetry can be tested by
calling these methods with a fake clock.

- Positions are stamped with the daemon's clock on arrival (``PoseHistory``): MAVSDK's own
  timestamps are the autopilot's boot time. The yaw stored with a pose is the latest attitude.
- ``last_telemetry_s`` moves on position, mode and armed samples (the streams that come at a
  steady rate or on change); the link-loss check ages it (F1).
- ``last_heartbeat_s`` moves on mode and armed samples only: MAVSDK hands one of each over per
  HEARTBEAT (1 Hz on PX4), so its age is the heartbeat's. The daemon ages it against
  ``failsafe.link_lost_s`` itself (F2): MAVSDK's own ``connected`` (below) waits a fixed 3 s,
  which with a tick on top would not fit the row's 3 s.
- ``connected`` is MAVSDK's heartbeat-based state (3 s): the fallback for heartbeats lost while
  telemetry still flows (F2).
- PX4's boot time: ODOMETRY (30 Hz on PX4's API link) is the one MAVSDK stream that hands over
  the autopilot's own stamp (``time_usec``, boot time). Each sample gives ``daemon clock at
  receipt - time_usec``, i.e. the offset plus that sample's transport delay (>= 0), so the
  minimum over the flight is the best estimate of the offset (``px4_boot_offset_s``). The two
  crystals drift apart by tens of ppm (about 1 ms a minute), which the minimum does not follow.
  A PX4 reboot restarts its clock: the offset jumps up and the minimum keeps the first boot's.
- ``changed`` is set on every sample that moves ``last_telemetry_s``: a step that waits for the
  vehicle (armed, altitude, a mode) waits on it and looks again.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Callable

import numpy as np

from onboard.pipeline import PoseHistory
from onboard.vehicle import Attitude, PoseSample

log = logging.getLogger("onboard.daemon")  # a part of the daemon: its log lines read as before


class TelemetryCache:
    def __init__(self, clock: Callable[[], float]) -> None:
        self._clock = clock
        self.poses = PoseHistory()
        self.yaw_rad = 0.0
        self.roll_rad = 0.0
        self.pitch_rad = 0.0
        self.mode: str | None = None
        self.armed = False
        self.home_seen = False
        self.connected = True
        self.last_telemetry_s = -math.inf
        self.last_heartbeat_s = -math.inf
        self.px4_boot_offset_s: float | None = None  # daemon clock minus PX4 boot time
        self.px4_boot_samples = 0
        self.position_seen = asyncio.Event()
        self.home = asyncio.Event()
        self.changed = asyncio.Event()

    def _fresh(self) -> None:
        self.last_telemetry_s = self._clock()
        self.changed.set()

    def on_position(self, s: PoseSample) -> None:
        self.poses.add(self._clock(), np.array(s.pos_m), np.array(s.vel_m_s), self.yaw_rad)
        self.position_seen.set()
        self._fresh()

    def on_attitude(self, a: Attitude) -> None:
        self.roll_rad, self.pitch_rad, self.yaw_rad = a.roll_rad, a.pitch_rad, a.yaw_rad

    def on_mode(self, mode: str) -> bool:
        """Returns whether the mode changed (the daemon logs the change)."""
        changed = mode != self.mode
        self.mode = mode
        self.last_heartbeat_s = self._clock()
        self._fresh()
        return changed

    def on_armed(self, armed: bool) -> None:
        self.armed = armed
        self.last_heartbeat_s = self._clock()
        self._fresh()

    def on_home(self) -> None:
        self.home_seen = True
        self.home.set()

    def on_odometry(self, time_usec: int) -> None:
        offset_s = self._clock() - time_usec * 1e-6
        if self.px4_boot_offset_s is None or offset_s < self.px4_boot_offset_s:
            self.px4_boot_offset_s = offset_s
        self.px4_boot_samples += 1

    def px4_boot(self) -> tuple[float | None, int]:
        """(offset of the daemon clock to PX4's boot time in s or None, samples it rests on)."""
        return self.px4_boot_offset_s, self.px4_boot_samples

    def on_connection(self, connected: bool) -> None:
        if not connected:
            log.error("MAVSDK reports the autopilot disconnected (no heartbeat)")
        self.connected = connected

    async def wait_change(self) -> None:
        """Until the next sample that moves ``last_telemetry_s`` (the caller owns the bound)."""
        self.changed.clear()
        await self.changed.wait()

    def altitude_m(self) -> float | None:
        """Height above home (-down) of the newest pose, None before the first."""
        latest = self.poses.latest()
        return None if latest is None else float(-latest[1][2])

"""The MAVSDK 4 adapter: the only module that imports ``mavsdk``.

MAVSDK 4 is the native binding (ctypes over ``libcmavsdk.so``); its asyncio wrappers are
``run_in_executor`` around blocking C calls, and its telemetry subscriptions are async generators.
Quirks that bite here (shared/notes/MAVSDK4_AND_PX4_FACTS.md):

- We present ourselves as a COMPANION_COMPUTER (sysid 1 / compid 195); the GCS default makes PX4
  treat us as a ground station, which hides the right failsafes.
- ``first_autopilot`` takes the first autopilot it hears; we instead wait for the configured
  system id and ignore any other (F20).
- ``offboard.start()`` needs a prior ``set_*()``; after a non-OFFBOARD heartbeat MAVSDK silently
  stops re-sending, so every (re)start is preceded by a fresh setpoint.
- MAVSDK re-sends the last setpoint at 20 Hz by itself. The watchdog therefore needs a path that
  works while the event loop is blocked: :meth:`Vehicle.emergency_zero_and_hold` calls the
  *sync* plugins (``mavsdk.plugins.offboard.Offboard``, ``mavsdk.plugins.action.Action``) straight
  from the watchdog's thread. The C library is thread-safe (the asyncio wrappers already call it
  from executor threads).
- ``set_velocity_ned`` returns success even with the link down; liveness comes from telemetry.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import AsyncIterator
from dataclasses import dataclass
from typing import Any

import mavsdk
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkConnectionError
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.offboard import OffboardAsync, OffboardError, VelocityNedYaw
from mavsdk.asyncio.plugins.param import ParamAsync, ParamError
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync
from mavsdk.plugins.action import Action as SyncAction
from mavsdk.plugins.offboard import Offboard as SyncOffboard

from onboard.params import PARAM_TYPE_INT32

log = logging.getLogger(__name__)

OFFBOARD = "OFFBOARD"
HOLD = "HOLD"
LAND = "LAND"


class VehicleError(RuntimeError):
    """A vehicle request failed: ``origin`` names it, ``result`` is MAVSDK's result (if any)."""

    def __init__(self, origin: str, result: Any = None, detail: str = "") -> None:
        name = getattr(result, "name", None) or (str(result) if result is not None else "")
        msg = f"{origin}: {name}" if name else origin
        super().__init__(f"{msg}{': ' + detail if detail else ''}")
        self.origin = origin
        self.result = result


@dataclass(frozen=True)
class PoseSample:
    pos_m: tuple[float, float, float]
    vel_m_s: tuple[float, float, float]


@dataclass(frozen=True)
class Attitude:
    roll_rad: float
    pitch_rad: float
    yaw_rad: float


def _refuse_nonfinite(v_m_s: tuple[float, float, float], yaw_deg: float) -> None:
    # Last line of defence: nothing non-finite may reach the autopilot.
    if not all(math.isfinite(x) for x in v_m_s) or not math.isfinite(yaw_deg):
        raise VehicleError("set_velocity_ned", detail=f"non-finite setpoint {v_m_s}")


def _mavsdk_log(level: Any, message: str, _file: str | None, _line: int) -> bool:
    # MAVSDK writes to stderr by default; route it into our logging instead.
    logging.getLogger("mavsdk").debug("%s: %s", getattr(level, "name", level), message)
    return True


class Vehicle:
    """One autopilot over one MAVSDK link. Async methods take no timeout: the caller owns it."""

    def __init__(self, url: str, autopilot_sysid: int) -> None:
        self.url = url
        self.sysid = autopilot_sysid
        self._mavsdk: Mavsdk | None = None
        self._system: Any = None
        self.telemetry: TelemetryAsync | None = None
        self.offboard: OffboardAsync | None = None
        self.action: ActionAsync | None = None
        self.param: ParamAsync | None = None
        self._sync_offboard: SyncOffboard | None = None
        self._sync_action: SyncAction | None = None
        # The yaw every zero-velocity setpoint carries (a velocity without a yaw argument, the
        # watchdog's): 0 = north, as contract v1 always flies; a v2 flight keeps it at its last
        # yaw setpoint, so stopping does not also turn the vehicle north.
        self.hold_yaw_deg = 0.0

    async def connect(self) -> None:
        """Open the link and wait until the configured autopilot's system id shows up."""
        mavsdk.log_subscribe(_mavsdk_log)
        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        self._mavsdk = Mavsdk(cfg)
        try:
            await self._mavsdk.add_any_connection(self.url)
        except MavsdkConnectionError as e:
            raise VehicleError("connect", detail=f"{self.url}: {e}") from None
        while True:
            for s in await self._mavsdk.get_systems():
                if await s.has_autopilot() and await s.get_system_id() == self.sysid:
                    self._bind(s)
                    return
            await asyncio.sleep(0.1)

    def _bind(self, system: Any) -> None:
        self._system = system
        self.telemetry = TelemetryAsync(system)
        self.offboard = OffboardAsync(system)
        self.action = ActionAsync(system)
        self.param = ParamAsync(system)
        self._sync_offboard = self.offboard._plugin
        self._sync_action = self.action._plugin
        log.info("connected to autopilot sysid %d on %s", self.sysid, self.url)

    def close(self) -> None:
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None

    # -- telemetry streams (one task each in the daemon) --------------------------------------
    async def positions(self) -> AsyncIterator[PoseSample]:
        assert self.telemetry is not None
        async for pv in self.telemetry.subscribe_position_velocity_ned():
            p, v = pv.position, pv.velocity
            yield PoseSample((p.north_m, p.east_m, p.down_m), (v.north_m_s, v.east_m_s, v.down_m_s))

    async def attitudes(self) -> AsyncIterator[Attitude]:
        assert self.telemetry is not None
        async for e in self.telemetry.subscribe_attitude_euler():
            yield Attitude(math.radians(e.roll_deg), math.radians(e.pitch_deg),
                           math.radians(e.yaw_deg))

    async def flight_modes(self) -> AsyncIterator[str]:
        assert self.telemetry is not None
        async for m in self.telemetry.subscribe_flight_mode():
            yield FlightMode(m).name if isinstance(m, int) else str(getattr(m, "name", m))

    async def armed_states(self) -> AsyncIterator[bool]:
        assert self.telemetry is not None
        async for a in self.telemetry.subscribe_armed():
            yield bool(a)

    async def home_positions(self) -> AsyncIterator[tuple[float, float, float]]:
        assert self.telemetry is not None
        async for h in self.telemetry.subscribe_home():
            yield (h.latitude_deg, h.longitude_deg, h.absolute_altitude_m)

    async def odometry_stamps(self) -> AsyncIterator[int]:
        """ODOMETRY's ``time_usec``: the autopilot's boot time (PX4's hrt clock), in microseconds."""
        assert self.telemetry is not None
        async for o in self.telemetry.subscribe_odometry():
            yield int(o.time_usec)

    async def connection_states(self) -> AsyncIterator[bool]:
        async for c in self._system.is_connected_state():
            yield bool(c)

    # -- requests ----------------------------------------------------------------------------
    async def all_params(self) -> dict[str, float | int]:
        assert self.param is not None
        try:
            ap = await self.param.get_all_params()
        except Exception as e:  # ParamError and friends: report uniformly
            raise VehicleError("get_all_params", getattr(e, "result", None), str(e)) from None
        out: dict[str, float | int] = {p.name: int(p.value) for p in ap.int_params}
        out.update({p.name: float(p.value) for p in ap.float_params})
        return out

    async def get_param(self, name: str, param_type: int) -> float | int:
        """One parameter read from the vehicle (not MAVSDK's cache of the last list)."""
        assert self.param is not None
        try:
            if param_type == PARAM_TYPE_INT32:
                return int(await self.param.get_param_int(name))
            return float(await self.param.get_param_float(name))
        except ParamError as e:
            raise VehicleError(f"get_param {name}", e.result) from None

    async def set_param(self, name: str, value: float | int, param_type: int) -> None:
        """PARAM_SET with the file's type. MAVSDK waits for the vehicle's PARAM_VALUE echo and
        fails with TIMEOUT when none comes (PX4 stays silent for an unknown name or a type
        that differs from the stored one) or WRONG_TYPE when its cached list knows the type."""
        assert self.param is not None
        try:
            if param_type == PARAM_TYPE_INT32:
                await self.param.set_param_int(name, int(value))
            else:
                await self.param.set_param_float(name, float(value))
        except ParamError as e:
            raise VehicleError(f"set_param {name}", e.result) from None

    async def arm(self) -> None:
        assert self.action is not None
        try:
            await self.action.arm()
        except ActionError as e:
            raise VehicleError("arm", e.result) from None

    async def takeoff(self, altitude_m: float) -> None:
        assert self.action is not None
        try:
            await self.action.set_takeoff_altitude(altitude_m)
            await self.action.takeoff()
        except ActionError as e:
            raise VehicleError("takeoff", e.result) from None

    async def hold(self) -> None:
        assert self.action is not None
        try:
            await self.action.hold()
        except ActionError as e:
            raise VehicleError("hold", e.result) from None

    async def land(self) -> None:
        assert self.action is not None
        try:
            await self.action.land()
        except ActionError as e:
            raise VehicleError("land", e.result) from None

    async def set_velocity_ned(
        self, v_m_s: tuple[float, float, float], yaw_deg: float | None = None
    ) -> None:
        assert self.offboard is not None
        yaw_deg = self.hold_yaw_deg if yaw_deg is None else yaw_deg
        _refuse_nonfinite(v_m_s, yaw_deg)
        try:
            await self.offboard.set_velocity_ned(VelocityNedYaw(*v_m_s, yaw_deg))
        except OffboardError as e:
            raise VehicleError("set_velocity_ned", e.result) from None

    def set_velocity_ned_now(
        self, v_m_s: tuple[float, float, float], yaw_deg: float | None = None
    ) -> None:
        """The control tick's send: the sync plugin called on the loop thread. It only queues one
        MAVLink message, a fraction of the async wrapper's executor round trip (docs/onboard.md
        has both). Should it ever block, the watchdog trips."""
        assert self._sync_offboard is not None
        yaw_deg = self.hold_yaw_deg if yaw_deg is None else yaw_deg
        _refuse_nonfinite(v_m_s, yaw_deg)
        try:
            self._sync_offboard.set_velocity_ned(VelocityNedYaw(*v_m_s, yaw_deg))
        except OffboardError as e:
            raise VehicleError("set_velocity_ned", e.result) from None

    async def start_offboard(self) -> None:
        assert self.offboard is not None
        try:
            await self.offboard.start()
        except OffboardError as e:
            raise VehicleError("offboard.start", e.result) from None

    async def stop_offboard(self) -> None:
        """Leave offboard: PX4 goes to Hold."""
        assert self.offboard is not None
        try:
            await self.offboard.stop()
        except OffboardError as e:
            raise VehicleError("offboard.stop", e.result) from None

    # -- the watchdog's path (any thread, no event loop) --------------------------------------
    def emergency_zero_and_hold(self) -> None:
        """Zero velocity (what MAVSDK's 20 Hz re-send then carries), then Hold. Blocking."""
        if self._sync_offboard is None or self._sync_action is None:
            return
        try:
            self._sync_offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, self.hold_yaw_deg))
        except Exception as e:  # the watchdog must reach the Hold request whatever happens
            log.error("watchdog: zero setpoint failed: %s", e)
        try:
            self._sync_offboard.stop()
        except Exception as e:
            log.error("watchdog: offboard stop failed (%s); trying action.hold", e)
            try:
                self._sync_action.hold()
            except Exception as e2:
                log.error("watchdog: hold failed: %s", e2)

"""Acceptance: the real MAVSDK 4 asyncio client (never mocked) flies the mock PX4.

One in-process mock per module, reset before each test; a fresh MAVSDK instance per test (it
discovers the autopilot within one heartbeat)."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass

import numpy as np
import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.offboard import OffboardAsync, OffboardError, VelocityNedYaw
from mavsdk.asyncio.plugins.param import ParamAsync, ParamError
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

from sitl.params import load_params, values
from sitl.world import VehicleBatch, VehicleParams

pytestmark = [pytest.mark.integration, pytest.mark.slow]

#: PX4 SIH's velocity step response (shared/notes/MAVSDK4_AND_PX4_FACTS.md).
SIH_T_S = np.array([0.2, 0.4, 0.6, 0.8, 1.0, 1.4, 2.0, 3.0, 3.8])
SIH_NORTH_2 = np.array([0.07, 0.45, 0.88, 1.18, 1.33, 1.45, 1.51, 1.58, 1.63])
SIH_EAST_3 = np.array([0.14, 0.73, 1.31, 1.73, 1.97, 2.17, 2.28, 2.37, 2.44])
#: A mode or arm change reaches MAVSDK with the next 1 Hz heartbeat (as on PX4), plus margin.
HEARTBEAT_LAG_S = 1.5


@dataclass
class Drone:
    system: object
    tel: TelemetryAsync
    act: ActionAsync
    off: OffboardAsync
    par: ParamAsync


@contextlib.asynccontextmanager
async def connect(port: int) -> AsyncIterator[Drone]:
    cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
    async with Mavsdk(cfg) as m:
        await m.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await m.first_autopilot(timeout_s=10)
        assert system is not None, "MAVSDK found no autopilot"
        yield Drone(system, TelemetryAsync(system), ActionAsync(system), OffboardAsync(system),
                    ParamAsync(system))


async def wait_for(pred, timeout_s: float, period_s: float = 0.05) -> float:
    """Seconds until ``await pred()`` is true; fails after ``timeout_s``."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if await pred():
            return time.monotonic() - t0
        await asyncio.sleep(period_s)
    raise AssertionError(f"condition not met within {timeout_s} s")


async def start_offboard_hover(d: Drone) -> None:
    await d.off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
    await d.off.start()
    await wait_for(lambda: _mode_is(d, FlightMode.OFFBOARD), 2.0)


async def _position_known(d: Drone) -> bool:
    return bool(np.isfinite((await d.tel.position_velocity_ned()).position.north_m))


async def _mode_is(d: Drone, mode: FlightMode) -> bool:
    return await d.tel.flight_mode() == mode


def test_params_read_write_and_type_mismatch(mock):
    async def run() -> None:
        async with connect(mock.api_port) as d:
            assert await d.par.get_param_float("COM_OF_LOSS_T") == pytest.approx(0.5)
            assert await d.par.get_param_int("COM_OBL_RC_ACT") == 5
            await d.par.set_param_int("COM_OBL_RC_ACT", 4)
            await d.par.set_param_float("MPC_XY_VEL_MAX", 4.5)
            assert await d.par.get_param_int("COM_OBL_RC_ACT") == 4
            assert await d.par.get_param_float("MPC_XY_VEL_MAX") == pytest.approx(4.5)
            with pytest.raises(ParamError):
                await d.par.set_param_float("COM_OBL_RC_ACT", 3.0)
            assert await d.par.get_param_int("COM_OBL_RC_ACT") == 4
    asyncio.run(run())
    assert mock.ctl.status()["counters"]["rx_messages"] > 0


def test_arm_takeoff_offboard_move_hold_land_disarm(mock):
    async def run() -> None:
        async with connect(mock.api_port) as d:
            await d.act.arm()
            await wait_for(d.tel.armed, HEARTBEAT_LAG_S)
            await d.act.takeoff()
            # Hold was the mode before: wait for TAKEOFF to show (the next heartbeat) first
            await wait_for(lambda: _mode_is(d, FlightMode.TAKEOFF), HEARTBEAT_LAG_S)
            # spool-up 1 s, 1.9 s of ramp to lift-off, the climb, the next heartbeat
            await wait_for(lambda: _mode_is(d, FlightMode.HOLD), 10.0)
            pv = await d.tel.position_velocity_ned()
            assert -pv.position.down_m == pytest.approx(2.5, abs=0.15)
            assert await d.tel.in_air()
            # MAVSDK itself refuses a start with no setpoint set.
            with pytest.raises(OffboardError):
                await d.off.start()
            await start_offboard_hover(d)
            await asyncio.sleep(0.5)
            x0 = (await d.tel.position_velocity_ned()).position.north_m
            t_cmd = time.monotonic()
            await d.off.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0))
            await asyncio.sleep(3.0)
            await d.off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
            await asyncio.sleep(3.0)
            x1 = (await d.tel.position_velocity_ned()).position.north_m
            sps = mock.ctl.setpoints(since_s=t_cmd - 0.01)
            predicted = _predict_north_displacement(sps, time.monotonic())
            assert x1 - x0 == pytest.approx(predicted, rel=0.05)
            assert 2.0 < predicted < 3.0  # the vehicle lags a 3 m command, as PX4 does
            await d.off.stop()
            await wait_for(lambda: _mode_is(d, FlightMode.HOLD), HEARTBEAT_LAG_S)
            await d.act.land()
            await wait_for(lambda: _not(d.tel.in_air), 8.0)
            await wait_for(lambda: _not(d.tel.armed), 4.0)  # auto-disarm after COM_DISARM_LAND
    asyncio.run(run())
    gt = mock.ctl.ground_truth()
    modes = [m["to"] for m in gt["mode_changes"]]
    assert modes[-5:] == ["TAKEOFF", "HOLD", "OFFBOARD", "HOLD", "LAND"]
    assert gt["collisions"] == []


async def _not(coro_fn) -> bool:
    return not await coro_fn()


def _predict_north_displacement(sps: list[dict], t_end: float) -> float:
    """Replay the setpoints the mock received through the shared vehicle model."""
    vp = VehicleParams().with_limits_from_params(values(load_params()))
    veh = VehicleBatch(1, 0.01, "px4", vp)
    veh.reset(np.ones(1, dtype=bool), np.zeros((1, 3)))
    t = sps[0]["t_s"]
    i = 0
    cmd = np.zeros((1, 3))
    while t < t_end:
        while i < len(sps) and sps[i]["t_s"] <= t:
            cmd[0, 0] = sps[i]["vx_m_s"]
            i += 1
        veh.step(cmd)
        t += 0.01
    return float(veh.pos_m[0, 0])


@pytest.mark.parametrize(("axis", "step_m_s", "table"), [(0, 2.0, SIH_NORTH_2), (1, 3.0, SIH_EAST_3)],
                         ids=["north_0_to_2", "east_0_to_3"])
def test_velocity_step_response_matches_px4_sih(mock, axis, step_m_s, table):
    async def run() -> tuple[np.ndarray, np.ndarray, float]:
        async with connect(mock.api_port) as d:
            await start_offboard_hover(d)
            await asyncio.sleep(0.5)
            samples: list[tuple[float, float]] = []

            async def record() -> None:
                async for pv in d.tel.subscribe_position_velocity_ned():
                    v = (pv.velocity.north_m_s, pv.velocity.east_m_s)[axis]
                    samples.append((time.monotonic(), v))

            task = asyncio.create_task(record())
            await asyncio.sleep(0.2)
            cmd = [0.0, 0.0]
            cmd[axis] = step_m_s
            t_step = time.monotonic()
            await d.off.set_velocity_ned(VelocityNedYaw(cmd[0], cmd[1], 0.0, 0.0))
            await asyncio.sleep(4.0)
            task.cancel()
            s = np.array(samples)
            return s[:, 0] - t_step, s[:, 1], t_step

    # A measurement is only valid if neither process was paused during it: a paused mock
    # drops the physics beyond 100 ms of catch-up (``resyncs``), a paused client stamps late
    # telemetry as it drains. Shared test hosts pause now and then (docs/sitl.md), so up to
    # three measurements are taken and the first undisturbed one is judged.
    for _attempt in range(3):
        mock.ctl.reset(position_m=[0.0, 0.0, -4.0], hovering=True)
        resyncs_before = mock.ctl.status()["counters"]["resyncs"]
        t, v, t_step = asyncio.run(run())
        # The step's true start is when the mock got the setpoint (MAVSDK adds ~0.5 ms).
        first = mock.ctl.setpoints(since_s=t_step)[0]["t_s"]
        paused = (mock.ctl.status()["counters"]["resyncs"] > resyncs_before
                  or np.diff(t).max() > 0.1 or first - t_step > 0.05)
        if not paused:
            break
    assert not paused, "the host paused during all three measurements"
    measured = np.interp(SIH_T_S, t - (first - t_step), v)
    # 15 % of the table value; at 0.2 s (0.07 m/s) one 10 ms physics tick and the 33 ms telemetry
    # sampling alone are worth ~0.02 m/s, hence the absolute floor.
    tol = np.maximum(0.15 * table, 0.03)
    assert np.all(np.abs(measured - table) <= tol), (measured.round(3), table)


def test_setpoint_loss_triggers_the_failsafe_after_com_of_loss_t(mock):
    mock.ctl.reset(position_m=[0.0, 0.0, -3.0], hovering=True)

    async def run() -> None:
        async with connect(mock.api_port) as d:
            await start_offboard_hover(d)
            await asyncio.sleep(0.5)
        # Leaving the context destroys MAVSDK: its 20 Hz re-send stops, as if the companion died.
    asyncio.run(run())
    time.sleep(1.0)
    gt = mock.ctl.ground_truth()
    last_sp = mock.ctl.setpoints()[-1]["t_s"]
    fs = [m for m in gt["mode_changes"] if m["reason"].startswith("failsafe")]
    assert fs and fs[-1]["to"] == "HOLD"  # COM_OBL_RC_ACT = 5
    assert fs[-1]["t_s"] - last_sp == pytest.approx(0.5, abs=0.1)
    assert any("offboard" in e["text"].lower() for e in gt["events"] if e["kind"] == "statustext")


# --- faults: each one's effect as MAVSDK sees it ----------------------------------------------


async def _connection_states(d: Drone, out: list[tuple[float, bool]]) -> None:
    async for state in d.system.is_connected_state():
        out.append((time.monotonic(), state))


def test_drop_heartbeats_and_drop_all_disconnect_mavsdk(mock):
    async def run() -> None:
        async with connect(mock.api_port) as d:
            states: list[tuple[float, bool]] = []
            task = asyncio.create_task(_connection_states(d, states))
            await asyncio.sleep(0.3)
            t0 = time.monotonic()
            mock.ctl.drop_heartbeats(True)
            await wait_for(lambda: _false_after(states, t0), 5.0)
            t_lost = next(t for t, s in states if t > t0 and not s) - t0
            assert 2.0 < t_lost < 4.5
            mock.ctl.drop_heartbeats(False)
            await wait_for(lambda: _true_after(states, t0 + t_lost), 3.0)
            # Full link loss: also disconnected, and telemetry stops arriving.
            t1 = time.monotonic()
            mock.ctl.drop_all(True)
            await wait_for(lambda: _false_after(states, t1), 5.0)
            counters0 = mock.ctl.status()["counters"]["rx_messages"]
            await asyncio.sleep(0.5)
            assert mock.ctl.status()["counters"]["rx_messages"] == counters0  # nothing read
            mock.ctl.drop_all(False)
            task.cancel()
    asyncio.run(run())


async def _false_after(states, t0) -> bool:
    return any(t > t0 and not s for t, s in states)


async def _true_after(states, t0) -> bool:
    return any(t > t0 and s for t, s in states)


def test_nack_and_ignore_commands(mock):
    async def run() -> None:
        async with connect(mock.api_port) as d:
            mock.ctl.nack(400, True)
            with pytest.raises(ActionError, match="DENIED"):
                await d.act.arm()
            mock.ctl.nack(400, False)
            mock.ctl.ignore(400, True)
            t0 = time.monotonic()
            with pytest.raises(ActionError, match="TIMEOUT"):
                await d.act.arm()
            assert time.monotonic() - t0 > 0.5
            mock.ctl.ignore(400, False)
            await d.act.arm()
            await wait_for(d.tel.armed, HEARTBEAT_LAG_S)
    asyncio.run(run())


def test_operator_mode_change_param_override_and_drift(mock):
    mock.ctl.reset(position_m=[0.0, 0.0, -3.0], hovering=True)

    async def run() -> None:
        async with connect(mock.api_port) as d:
            await wait_for(lambda: _mode_is(d, FlightMode.HOLD), 2.0)
            mock.ctl.set_mode("POSCTL")
            dt = await wait_for(lambda: _mode_is(d, FlightMode.POSCTL), HEARTBEAT_LAG_S, 0.01)
            assert dt <= 1.1  # the next 1 Hz heartbeat carries it: no extra one
            mock.ctl.set_param("COM_OF_LOSS_T", 0.8)
            assert await d.par.get_param_float("COM_OF_LOSS_T") == pytest.approx(0.8)
            await wait_for(lambda: _position_known(d), 2.0)
            p0 = (await d.tel.position_velocity_ned()).position
            t0 = time.monotonic()
            mock.ctl.drift([0.5, -0.5, 0.0])
            await asyncio.sleep(1.0)
            p1 = (await d.tel.position_velocity_ned()).position
            dt_s = time.monotonic() - t0
            assert p1.north_m - p0.north_m == pytest.approx(0.5 * dt_s, abs=0.1)
            assert p1.east_m - p0.east_m == pytest.approx(-0.5 * dt_s, abs=0.1)
            true_pos = mock.ctl.status()["position_m"]
            assert true_pos[:2] == pytest.approx([0.0, 0.0], abs=0.05)  # only the estimate moved
    asyncio.run(run())


def test_offboard_takeoff_from_the_ground_the_issue_flow(mock):
    """Issue 14's flow: arm on the ground, -1 m/s up, start offboard, wait for OFFBOARD, sleep
    3 s. Real PX4 SIH climbed 0.97 m, the mock without spool-up and take-off ramp 3.61 m. The
    wait for OFFBOARD is the heartbeat's phase, so the climb is judged against the fake-clock
    model of the same flow with the wait this run had."""
    from tests.sitl.test_px4_strict import _offboard_takeoff_climb_m

    async def run() -> tuple[float, float]:
        async with connect(mock.api_port) as d:
            await d.act.arm()
            await d.off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, -1.0, 0.0))
            await d.off.start()
            wait_s = await wait_for(lambda: _mode_is(d, FlightMode.OFFBOARD), HEARTBEAT_LAG_S,
                                    0.01)
            await asyncio.sleep(3.0)
            climbed = -(await d.tel.position_velocity_ned()).position.down_m
            await d.off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
            return wait_s, climbed

    wait_s, climbed = asyncio.run(run())
    assert 0.1 < climbed < 1.3, climbed  # real SIH 0.97 m; never the old 3.61 m
    assert climbed == pytest.approx(_offboard_takeoff_climb_m(wait_s), abs=0.2)

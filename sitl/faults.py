"""The control port's handlers: faults to inject and the ground truth to read back.

The JSON-lines protocol is ``sitl.control``'s; each request ``{"cmd": name, "args": {...}}``
becomes ``handler(**args)`` here, under the mock's lock. A bad command or argument raises
ValueError (or TypeError for a wrong argument name) naming it, which the server returns as
``{"ok": false, "error": ...}``. Each fault lives on the part it acts on:

======================  ==============================================================
``drop_all(on)``         ``Link``: nothing in, nothing out
``delay(seconds)``       ``Link``: one-way latency in [0, 10] s, both directions
``drop_heartbeats(on)``  ``Telemetry``: only heartbeats vanish
``nack(command_id, on)`` ``Router``: that command is answered DENIED
``ignore(command_id,     ``Router``: that command gets no ACK
on)``
``drift(vel_m_s)``       ``FlightModel``: the reported position walks away from the truth
``camera_blackout(on)``  the camera streamer sends nothing
``camera_garble(on)``    the camera streamer sends garbage
======================  ==============================================================

and ``status()``, ``set_mode(name)`` (an operator's mode switch, with RC: any of
``PX4_MODES``, the manual ones included, which MAVLink requests cannot reach without RC),
``set_param(name, value)``
(announced on every link, as PX4 does), ``setpoints(since_s)``, ``trajectory(since_s)``,
``ground_truth()``, ``reset(position_m, hovering)`` and ``shutdown()``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from sitl.commander import PX4_MODES

if TYPE_CHECKING:
    from sitl.mock_px4 import MockPX4

_MAX_DELAY_S = 10.0


class ControlHandlers:
    """One method per control command, over the mock's parts."""

    def __init__(self, mock: MockPX4) -> None:
        self.mock = mock
        self.table: dict[str, Callable[..., Any]] = {
            "status": mock.status,
            "drop_all": self.drop_all,
            "delay": self.delay,
            "drop_heartbeats": self.drop_heartbeats,
            "nack": self.nack,
            "ignore": self.ignore,
            "set_mode": self.set_mode,
            "set_param": self.set_param,
            "drift": self.drift,
            "camera_blackout": self.camera_blackout,
            "camera_garble": self.camera_garble,
            "setpoints": self.setpoints,
            "trajectory": self.trajectory,
            "ground_truth": self.ground_truth,
            "reset": self.reset,
            "shutdown": self.shutdown,
        }

    def faults(self) -> dict[str, Any]:
        """The active faults, for ``status()``."""
        m = self.mock
        return {"drop_all": m.link.drop_all, "drop_heartbeats": m.telemetry.drop_heartbeats,
                "delay_s": m.link.delay_s,
                "nack": sorted(m.router.nacked), "ignore": sorted(m.router.ignored),
                "drift_m_s": m.flight.drift_m_s.tolist()}

    def clear(self) -> None:
        m = self.mock
        m.link.drop_all = m.telemetry.drop_heartbeats = False
        m.link.delay_s = 0.0
        m.router.nacked.clear()
        m.router.ignored.clear()
        m.flight.drift_m_s = np.zeros(3)
        m.flight.drift_offset_m = np.zeros(3)
        if m.camera_streamer is not None:
            m.camera_streamer.blackout = m.camera_streamer.garble = False

    def drop_all(self, on: bool) -> None:
        self.mock.link.drop_all = bool(on)

    def delay(self, seconds: float) -> None:
        s = float(seconds)
        if not 0.0 <= s <= _MAX_DELAY_S:
            raise ValueError(f"seconds: delay must be in [0, 10], got {seconds!r}")
        self.mock.link.delay_s = s

    def drop_heartbeats(self, on: bool) -> None:
        self.mock.telemetry.drop_heartbeats = bool(on)

    def nack(self, command_id: int, on: bool) -> None:
        nacked = self.mock.router.nacked
        (nacked.add if on else nacked.discard)(int(command_id))

    def ignore(self, command_id: int, on: bool) -> None:
        ignored = self.mock.router.ignored
        (ignored.add if on else ignored.discard)(int(command_id))

    def set_mode(self, name: str) -> None:
        if name not in PX4_MODES:
            raise ValueError(f"name: mode must be one of {sorted(PX4_MODES)}, got {name!r}")
        self.mock.commander.set_mode(name, "operator", self.mock.clock())

    def set_param(self, name: str, value: float) -> Any:
        m = self.mock
        new = m.param_server.set_checked(name, value)
        m.telemetry.send(m.param_server.value_msg(name))  # PX4 announces it on every link
        return new

    def drift(self, vel_m_s: list[float]) -> None:
        """The estimate drifts at ``vel_m_s``: telemetry reports a position moving away from
        the truth (which the ground truth keeps); zero stops the drift, the offset stays."""
        v = np.asarray(vel_m_s, dtype=np.float64).reshape(-1)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            raise ValueError(f"vel_m_s: need 3 finite numbers, got {vel_m_s!r}")
        self.mock.flight.drift_m_s = v

    def camera_blackout(self, on: bool) -> None:
        if self.mock.camera_streamer is not None:
            self.mock.camera_streamer.blackout = bool(on)

    def camera_garble(self, on: bool) -> None:
        if self.mock.camera_streamer is not None:
            self.mock.camera_streamer.garble = bool(on)

    def setpoints(self, since_s: float | None = None) -> list[dict[str, Any]]:
        return self.mock.truth.setpoint_dicts(since_s)

    def trajectory(self, since_s: float | None = None) -> list[dict[str, Any]]:
        return self.mock.truth.trajectory_dicts(since_s)

    def ground_truth(self) -> dict[str, Any]:
        return self.mock.truth.summary(self.mock.summary_extra())

    def reset(self, position_m: list[float] | None = None, hovering: bool = False) -> None:
        """Back to boot: disarmed on the ground at ``position_m`` (default home), Hold, faults
        cleared, the boot parameters restored; ``hovering=True`` puts it armed in Hold at
        ``position_m`` instead (fast tests). The ground-truth history is kept."""
        m = self.mock
        self.clear()
        m.param_server.restore_boot()
        now = m.clock()
        m.reset_vehicle(np.zeros(3) if position_m is None else np.asarray(position_m),
                        now, hovering=hovering)
        m.truth.event(now, "reset", "control interface")  # the streams restart: due now

    def shutdown(self) -> None:
        self.mock.request_stop()

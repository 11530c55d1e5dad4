"""MAVLink in: parse each datagram, keep what is for us, hand each message to its part.

- Commands: ARM_DISARM (400), NAV_TAKEOFF (22), NAV_LAND (21), NAV_RETURN_TO_LAUNCH (20) and
  DO_SET_MODE (176) go to the commander; REQUEST_MESSAGE (512), SET_MESSAGE_INTERVAL (511)
  and REQUEST_AUTOPILOT_CAPABILITIES (520) to the telemetry.
- Commands (COMMAND_LONG / COMMAND_INT) for another system or component are ignored and
  counted (``foreign_messages``); so are setpoints for another system. Unknown commands get
  UNSUPPORTED. The ACK is targeted at the sender; answers that follow it
  (``Telemetry.after_ack``) go out after it, as on PX4.
- COMMAND_INT's x and y are integers on the wire; they reach the handlers as floats, in the
  param5/param6 slots, so both forms share one handler table.
- The ``nack`` fault answers DENIED for a command id; ``ignore`` sends no ACK at all.
- A datagram that does not parse never kills the autopilot: it counts as ``rx_bad``.
- Every message is handled at its read time ``t_rx`` (the mock's clock); setpoints also record
  the socket arrival (the kernel stamp, see ``sitl.link``), never later than ``t_rx``.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from sitl.clock import Clock
from sitl.commander import MODE_BY_PX4, Commander
from sitl.ground_truth import GroundTruth
from sitl.link import Addr
from sitl.param_server import ParamServer
from sitl.signing import MockSigning
from sitl.telemetry import Telemetry

log = logging.getLogger(__name__)

M = mavlink


class Router:
    """Dispatches received MAVLink to the commander, the telemetry and the parameters."""

    def __init__(self, sysid: int, commander: Commander, telemetry: Telemetry,
                 params: ParamServer, truth: GroundTruth, counters: dict[str, int],
                 lock: threading.RLock, clock: Clock) -> None:
        self.sysid = sysid
        self.commander = commander
        self.telemetry = telemetry
        self.params = params
        self.truth = truth
        self.counters = counters
        self.lock = lock
        self.clock = clock
        self.nacked: set[int] = set()  # fault: command ids answered DENIED
        self.ignored: set[int] = set()  # fault: command ids never answered
        self._rx = mavlink.MAVLink(None)
        self._rx.robust_parsing = True
        self.signing: MockSigning | None = None  # set by MockPX4 (sitl.signing)
        self._commands: dict[int, Callable[[tuple, float], int]] = {
            **commander.commands(), **telemetry.commands()}
        self._handlers: dict[str, Callable[[Any, Addr, float, float], None]] = {
            "COMMAND_LONG": self._on_command_long,
            "COMMAND_INT": self._on_command_int,
            "SET_MODE": self._on_set_mode,
            "SET_POSITION_TARGET_LOCAL_NED": self._on_setpoint,
            "PARAM_REQUEST_READ": self._on_param_request_read,
            "PARAM_REQUEST_LIST": self._on_param_request_list,
            "PARAM_SET": self._on_param_set,
            "TIMESYNC": lambda msg, addr, _t, _a: self.telemetry.timesync(msg, addr),
            "PING": lambda msg, addr, _t, _a: self.telemetry.ping(msg, addr),
            "SETUP_SIGNING": self._on_setup_signing,
        }

    @property
    def parser(self) -> Any:
        """The MAVLink parser every datagram goes through (signing verifies in it)."""
        return self._rx

    def receive(self, data: bytes, addr: Addr, t_arrival_s: float | None = None) -> None:
        """One datagram (the link's ``Receiver``)."""
        try:
            msgs = self._rx.parse_buffer(data) or []
        except Exception:  # a malformed datagram must never kill the autopilot
            self.counters["rx_bad"] += 1
            return
        t_rx = self.clock()
        t_arrival = t_rx if t_arrival_s is None else min(t_arrival_s, t_rx)
        with self.lock:
            for msg in msgs:
                self._handle(msg, addr, t_rx, t_arrival)

    def _handle(self, msg: Any, addr: Addr, t_rx: float, t_arrival: float) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            if self.signing is None or not self.signing.rejected(msg):
                self.counters["rx_bad"] += 1
            return
        self.counters["rx_messages"] += 1
        handler = self._handlers.get(mtype)
        if handler is not None:
            handler(msg, addr, t_rx, t_arrival)

    def _for_us(self, target_system: int, target_component: int | None = None) -> bool:
        if target_system not in (0, self.sysid):
            return False
        return target_component is None or target_component in (0, 1)

    # --- commands ---------------------------------------------------------------------------
    def _on_command_long(self, msg: Any, addr: Addr, t_rx: float, _a: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            self.counters["foreign_messages"] += 1
            return
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(msg, p, addr, t_rx)

    def _on_command_int(self, msg: Any, addr: Addr, t_rx: float, _a: float) -> None:
        if not self._for_us(msg.target_system, msg.target_component):
            self.counters["foreign_messages"] += 1
            return
        p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self._command(msg, p, addr, t_rx)

    def _command(self, msg: Any, p: tuple, addr: Addr, t_rx: float) -> None:
        command = msg.command
        if command in self.ignored:
            log.info("fault: ignoring command %d", command)
            return
        if command in self.nacked:
            result = M.MAV_RESULT_DENIED
            log.info("fault: NACK for command %d", command)
        else:
            fn = self._commands.get(command)
            result = fn(p, t_rx) if fn is not None else M.MAV_RESULT_UNSUPPORTED
        tel = self.telemetry
        tel.reply(tel.tx.command_ack_encode(command, result, 0, 0, msg.get_srcSystem(),
                                            msg.get_srcComponent()), addr)
        pending, tel.after_ack = tel.after_ack, []
        for m in pending:
            tel.reply(m, addr)

    def _on_set_mode(self, msg: Any, _addr: Addr, t_rx: float, _a: float) -> None:
        if not self._for_us(msg.target_system):
            return
        main = (msg.custom_mode >> 16) & 0xFF
        sub = (msg.custom_mode >> 24) & 0xFF
        name = MODE_BY_PX4.get((main, sub))
        if name is not None:
            self.commander.request_mode(name, "SET_MODE", t_rx)

    def _on_setpoint(self, msg: Any, _addr: Addr, t_rx: float, t_arrival: float) -> None:
        if not self._for_us(msg.target_system):
            self.counters["foreign_messages"] += 1
            return
        self.truth.setpoint((
            t_rx, msg.type_mask, msg.coordinate_frame, msg.x, msg.y, msg.z, msg.vx, msg.vy,
            msg.vz, msg.afx, msg.afy, msg.afz, msg.yaw, msg.yaw_rate, msg.get_srcSystem(),
            msg.get_srcComponent(), t_arrival,
        ))
        if not self.commander.on_setpoint(msg, t_rx):
            self.counters["setpoints_rejected"] += 1

    # --- parameters -------------------------------------------------------------------------
    def _on_param_request_read(self, msg: Any, addr: Addr, _t: float, _a: float) -> None:
        if self.params.for_us(msg):
            for m in self.params.on_request_read(msg):
                self.telemetry.reply(m, addr)

    def _on_param_request_list(self, msg: Any, addr: Addr, _t: float, _a: float) -> None:
        if self.params.for_us(msg):
            for m in self.params.on_request_list(msg):
                self.telemetry.reply(m, addr)

    def _on_param_set(self, msg: Any, addr: Addr, _t: float, _a: float) -> None:
        if self.params.for_us(msg):
            for m in self.params.on_set(msg):
                self.telemetry.reply(m, addr)

    def _on_setup_signing(self, msg: Any, _addr: Addr, _t: float, _a: float) -> None:
        if self.signing is not None and self._for_us(msg.target_system, msg.target_component):
            self.signing.on_setup_signing(msg, self.commander.flight.armed)

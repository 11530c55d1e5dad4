"""The mock's control interface: a JSON-lines TCP server on 127.0.0.1 and its client.

Protocol: one JSON object per line. Request ``{"cmd": "nack", "args": {"command_id": 400,
"on": true}}``; reply ``{"ok": true, "result": ...}`` or ``{"ok": false, "error": "..."}``.
Lines are limited to 64 KiB; the server never trusts the input beyond that and answers a bad
request with an error instead of dropping the connection.

Faults and queries (``MockControl`` methods): ``status()``, ``drop_all(on)``, ``delay(seconds)``,
``drop_heartbeats(on)``, ``nack(command_id, on)``, ``ignore(command_id, on)``,
``set_mode(name)``, ``set_param(name, value)``, ``drift(vel_m_s)``, ``camera_blackout(on)``,
``camera_garble(on)``, ``setpoints(since_s=None)``, ``trajectory(since_s=None)``,
``ground_truth()``, ``reset()``,
``shutdown()``.
"""

from __future__ import annotations

import json
import logging
import socket
import socketserver
import threading
from collections.abc import Callable, Sequence
from typing import Any

log = logging.getLogger(__name__)

MAX_LINE_BYTES = 64 * 1024


class ControlError(RuntimeError):
    """The mock refused a control request; the message is the mock's."""


class _Handler(socketserver.StreamRequestHandler):
    server: _Server

    def handle(self) -> None:
        while True:
            line = self.rfile.readline(MAX_LINE_BYTES + 1)
            if not line:
                return
            if len(line) > MAX_LINE_BYTES:
                self._answer({"ok": False, "error": f"request longer than {MAX_LINE_BYTES} bytes"})
                return
            self._answer(self._dispatch(line))

    def _dispatch(self, line: bytes) -> dict[str, Any]:
        try:
            req = json.loads(line)
            if not isinstance(req, dict) or not isinstance(req.get("cmd"), str):
                raise ValueError("request: need an object with a string 'cmd'")
            args = req.get("args") or {}
            if not isinstance(args, dict):
                raise ValueError("args: must be an object")
            return {"ok": True, "result": self.server.dispatch(req["cmd"], args)}
        except (ValueError, TypeError) as e:
            return {"ok": False, "error": str(e)}

    def _answer(self, reply: dict[str, Any]) -> None:
        try:
            self.wfile.write(json.dumps(reply, default=_jsonable).encode() + b"\n")
        except OSError:
            pass


def _jsonable(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    return str(o)


class _Server(socketserver.ThreadingTCPServer):
    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, addr: tuple[str, int], dispatch: Callable[[str, dict], Any]) -> None:
        self.dispatch = dispatch
        super().__init__(addr, _Handler)


class ControlServer:
    """Serves ``dispatch(cmd, args)`` on ``host:port`` (0 = ephemeral) in a daemon thread."""

    def __init__(self, dispatch: Callable[[str, dict], Any], port: int = 0,
                 host: str = "127.0.0.1") -> None:
        self._server = _Server((host, port), dispatch)
        self.port: int = self._server.server_address[1]
        self._thread = threading.Thread(target=self._server.serve_forever,
                                        kwargs={"poll_interval": 0.1}, name="mock-control",
                                        daemon=True)

    def start(self) -> ControlServer:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()


class MockControl:
    """Client of the control interface: ``MockControl(port).status()``."""

    def __init__(self, port: int, host: str = "127.0.0.1", timeout_s: float = 5.0) -> None:
        self._sock = socket.create_connection((host, port), timeout=timeout_s)
        self._file = self._sock.makefile("rwb")
        self._lock = threading.Lock()

    def close(self) -> None:
        try:
            self._file.close()
            self._sock.close()
        except OSError:
            pass

    def __enter__(self) -> MockControl:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def call(self, cmd: str, **args: Any) -> Any:
        with self._lock:
            self._file.write(json.dumps({"cmd": cmd, "args": args}).encode() + b"\n")
            self._file.flush()
            line = self._file.readline(16 * 1024 * 1024)
        if not line:
            raise ControlError(f"{cmd}: the mock closed the connection")
        reply = json.loads(line)
        if not reply.get("ok"):
            raise ControlError(f"{cmd}: {reply.get('error')}")
        return reply.get("result")

    def status(self) -> dict[str, Any]:
        return self.call("status")

    def drop_all(self, on: bool = True) -> None:
        self.call("drop_all", on=on)

    def delay(self, seconds: float) -> None:
        """Add ``seconds`` of one-way latency to all MAVLink traffic (0 = off)."""
        self.call("delay", seconds=seconds)

    def drop_heartbeats(self, on: bool = True) -> None:
        self.call("drop_heartbeats", on=on)

    def nack(self, command_id: int, on: bool = True) -> None:
        self.call("nack", command_id=command_id, on=on)

    def ignore(self, command_id: int, on: bool = True) -> None:
        self.call("ignore", command_id=command_id, on=on)

    def set_mode(self, name: str) -> None:
        self.call("set_mode", name=name)

    def set_param(self, name: str, value: float) -> float | int:
        return self.call("set_param", name=name, value=value)

    def drift(self, vel_m_s: Sequence[float]) -> None:
        self.call("drift", vel_m_s=[float(v) for v in vel_m_s])

    def camera_blackout(self, on: bool = True) -> None:
        self.call("camera_blackout", on=on)

    def camera_garble(self, on: bool = True) -> None:
        self.call("camera_garble", on=on)

    def setpoints(self, since_s: float | None = None) -> list[dict[str, Any]]:
        return self.call("setpoints", since_s=since_s)

    def trajectory(self, since_s: float | None = None) -> list[dict[str, Any]]:
        """The true trajectory (50 Hz rows: t_s, x/y/z_m, vx/vy/vz_m_s, yaw_rad, mode, armed)."""
        return self.call("trajectory", since_s=since_s)

    def ground_truth(self) -> dict[str, Any]:
        return self.call("ground_truth")

    def reset(self, position_m: Sequence[float] | None = None, hovering: bool = False) -> None:
        """Not a fault: back to the boot state between tests (``hovering``: armed in Hold at
        ``position_m``, which must then be in the air)."""
        self.call("reset", position_m=None if position_m is None else [float(v) for v in position_m],
                  hovering=hovering)

    def shutdown(self) -> None:
        try:
            self.call("shutdown")
        except (ControlError, OSError):
            pass  # the mock may close the socket before answering

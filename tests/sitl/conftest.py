"""Fixtures for the mock PX4: free ports, an in-process mock (fast), a mock process (the CLI),
and a MAVSDK connection helper. Processes stop terminate, wait, kill."""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from sitl.control import ControlServer, MockControl
from sitl.mock_px4 import MockConfig, MockPX4

REPO = Path(__file__).resolve().parents[2]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class InProcessMock:
    """A mock in a background thread with its control server; ``ctl`` is a MockControl."""

    def __init__(self, **cfg: Any) -> None:
        self.api_port = free_udp_port()
        self.mock = MockPX4(MockConfig(api_port=self.api_port, **cfg)).start()
        self.server = ControlServer(self.mock.control, 0).start()
        self.ctl = MockControl(self.server.port)

    def close(self) -> None:
        self.ctl.close()
        self.server.stop()
        self.mock.stop()


@pytest.fixture(scope="module")
def inproc() -> Iterator[InProcessMock]:
    m = InProcessMock()
    try:
        yield m
    finally:
        m.close()


@pytest.fixture
def mock(inproc: InProcessMock) -> InProcessMock:
    """The module's shared mock, reset to the boot state before each test."""
    inproc.ctl.reset()
    return inproc


def wait_ready_file(path: Path, proc: subprocess.Popen, timeout_s: float = 20.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"mock exited with {proc.returncode} before it was ready")
        if path.exists():
            return json.loads(path.read_text())
        time.sleep(0.05)
    raise TimeoutError(f"no ready file {path} after {timeout_s} s")


def stop_process(proc: subprocess.Popen, timeout_s: float = 5.0) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout_s)


@contextlib.contextmanager
def mock_process(tmp_path: Path, *extra: str) -> Iterator[tuple[subprocess.Popen, dict]]:
    ready = tmp_path / "ready.json"
    cmd = [sys.executable, "-m", "sitl.cli", "--api-port", str(free_udp_port()),
           "--control-port", "0", "--ready-file", str(ready), *extra]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    try:
        yield proc, wait_ready_file(ready, proc)
    finally:
        stop_process(proc)
        if proc.stderr is not None:
            proc.stderr.close()

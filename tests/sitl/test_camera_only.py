"""``kfrl-sitl --camera-only`` against the mock PX4 (which plays the real autopilot): it asks
for its two streams at the camera rate, renders only from the configured system, stops when
the pose goes stale and says so, resumes, and renders the full attitude when unstabilised."""

from __future__ import annotations

import math
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from onboard.course import load_course
from onboard.detection import camera_to_world
from sitl.camera import GateCamera
from sitl.camera_only import PoseSource
from tests.sitl.conftest import REPO, InProcessMock, free_udp_port, wait_ready_file

M = mavlink
RATE_HZ = 20.0


class Frames:
    """Counts camera datagrams arriving on a port, with their arrival times."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.times: list[float] = []
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.sock.recv(65536)
            except OSError:
                continue
            self.times.append(time.monotonic())

    def between(self, t0: float, t1: float) -> int:
        return sum(t0 <= t < t1 for t in self.times)

    def close(self) -> None:
        self._stop.set()
        self._th.join(1.0)
        self.sock.close()


def camera_only(tmp: Path, listen_port: int, camera_port: int, sysid: int = 1,
                extra: tuple[str, ...] = ()) -> tuple[subprocess.Popen, dict]:
    ready = tmp / f"camonly-{sysid}.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl.cli", "--camera-only", "--listen",
         f"udpin:127.0.0.1:{listen_port}", "--camera", "detections", "--camera-port",
         str(camera_port), "--camera-rate-hz", str(RATE_HZ), "--sysid", str(sysid),
         "--ready-file", str(ready), *extra],
        cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    return proc, wait_ready_file(ready, proc)


def finish(proc: subprocess.Popen) -> str:
    proc.send_signal(signal.SIGTERM)
    _out, err = proc.communicate(timeout=10)
    return err


@pytest.fixture
def gcs_mock() -> Iterator[tuple[InProcessMock, int]]:
    gcs_port = free_udp_port()
    m = InProcessMock(gcs_port=gcs_port)
    yield m, gcs_port
    m.close()


def test_requests_streams_renders_stops_when_stale_and_resumes(tmp_path, gcs_mock) -> None:
    mock, gcs_port = gcs_mock
    streams = mock.mock.telemetry.streams
    assert streams[M.MAVLINK_MSG_ID_LOCAL_POSITION_NED][0] != pytest.approx(1 / RATE_HZ)
    frames = Frames()
    proc, _ready = camera_only(tmp_path, gcs_port, frames.port)
    try:
        time.sleep(2.0)
        t_fresh = time.monotonic()
        time.sleep(1.0)
        # Both streams at the camera rate, as asked.
        for msg_id in (M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_ATTITUDE):
            assert streams[msg_id][0] == pytest.approx(1 / RATE_HZ)
        assert frames.between(t_fresh, t_fresh + 1.0) >= 0.6 * RATE_HZ
        mock.ctl.drop_all(True)  # the autopilot goes silent: the pose ages
        t_quiet = time.monotonic()
        time.sleep(1.5)
        # 0.2 s of stale pose plus a frame or two in flight, then nothing
        assert frames.between(t_quiet + 0.4, t_quiet + 1.5) == 0
        mock.ctl.drop_all(False)
        t_back = time.monotonic()
        time.sleep(1.5)
        assert frames.between(t_back + 0.5, t_back + 1.5) >= 0.6 * RATE_HZ
    finally:
        err = finish(proc)
        frames.close()
    assert "pose stale" in err and "pose fresh again" in err
    skipped = int(err.split(" skipped on a stale pose")[0].rsplit(", ", 1)[1].split()[0])
    assert skipped >= 0.8 * RATE_HZ  # about 1.3 s of frames not rendered, and counted


def _foreign_pose_sender(port: int, stop: threading.Event) -> None:
    """System 2 claiming to be an autopilot, with a pose, at 30 Hz."""
    _autopilot_pose(port, stop, {"pos": (0.0, 0.0, -2.0), "yaw": 0.0}, system_id=2)


@pytest.mark.parametrize("listen_to", [1, 2])
def test_only_the_configured_system_is_rendered(tmp_path: Path, listen_to: int) -> None:
    listen_port = free_udp_port()
    frames = Frames()
    stop = threading.Event()
    proc, _ready = camera_only(tmp_path, listen_port, frames.port, sysid=listen_to)
    sender = threading.Thread(target=_foreign_pose_sender, args=(listen_port, stop), daemon=True)
    sender.start()
    try:
        time.sleep(2.0)
        n = frames.between(time.monotonic() - 1.0, time.monotonic())
    finally:
        stop.set()
        sender.join(2.0)
        err = finish(proc)
        frames.close()
    if listen_to == 2:
        assert n >= 0.6 * RATE_HZ  # the same stream renders when it is the configured system
    else:
        assert n == 0
        ignored = int(err.split(" messages from other systems ignored")[0].rsplit(", ", 1)[1])
        assert ignored > 30


def _msg(mav: mavlink.MAVLink, msg: mavlink.MAVLink_message) -> mavlink.MAVLink_message:
    msg.pack(mav)  # sets the header (source system and component)
    return msg


def test_unstabilised_pose_carries_roll_and_pitch_and_the_render_uses_them() -> None:
    class _Conn:
        mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    mav = _Conn.mav
    now = [100.0]
    for stabilised, n in ((True, 2), (False, 4)):
        src = PoseSource(_Conn(), 1, RATE_HZ, stabilised=stabilised, clock=lambda: now[0])
        src.on_message(_msg(mav, mav.local_position_ned_encode(0, 1.0, 2.0, -3.0, 0, 0, 0)))
        src.on_message(_msg(mav, mav.attitude_encode(0, 0.1, -0.2, 0.3, 0, 0, 0)))
        p = src.pose()
        assert p is not None and len(p) == n
        if n == 4:
            assert p[1:] == pytest.approx((0.3, 0.1, -0.2))
        now[0] += 0.25
        assert src.pose() is None and src.stale_frames == 1
    course = load_course(None)
    cam = GateCamera(course)
    pos, yaw, roll, pitch = np.array([1.0, 2.0, -3.0]), 0.3, 0.1, -0.2
    point = np.array([9.0, 2.5, -2.0])
    opt = cam.ned_to_optical(point, pos, yaw, roll, pitch)
    # onboard's camera -> NED with the same attitude recovers the point
    (back, _range_m), = camera_to_world([opt], course.camera, pos, yaw, roll, pitch)
    assert back == pytest.approx(tuple(point), abs=1e-9)
    level = cam.ned_to_optical(point, pos, yaw)
    assert math.dist(level, opt) > 0.1  # the tilt moves the gate in the image


def _autopilot_pose(port: int, stop: threading.Event, pose: dict[str, Any],
                    system_id: int = 1) -> None:
    """``system_id`` as an autopilot at ``pose["pos"]`` with yaw ``pose["yaw"]``, at 30 Hz
    (``pose`` is read each time, so a test can move it)."""
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=system_id,
                                      source_component=1)
    k = 0
    while not stop.is_set():
        if k % 30 == 0:
            conn.mav.heartbeat_send(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0, 0)
        ms = k * 33
        conn.mav.local_position_ned_send(ms, *pose["pos"], 0.0, 0.0, 0.0)
        conn.mav.attitude_send(ms, 0.0, 0.0, pose["yaw"], 0.0, 0.0, 0.0)
        k += 1
        time.sleep(1 / 30)
    conn.close()


def _seen_gates(sock: socket.socket, n_gates: int, duration_s: float) -> list[set[int]]:
    """The gate indices of each detection datagram arriving within ``duration_s``."""
    from onboard.wire import parse_detection_datagram

    out = []
    deadline = time.monotonic() + duration_s
    while time.monotonic() < deadline:
        try:
            data = sock.recv(65536)
        except TimeoutError:
            continue
        out.append({d.gate_index for d in parse_detection_datagram(data, n_gates).detections})
    return out


def test_camera_only_renders_a_v2_course_from_the_autopilots_yaw(tmp_path: Path) -> None:
    """``--course slalom``: gates at +-45 deg. From 6 m in front of gate 0 facing along its
    normal (the yaw ATTITUDE reports), gate 0 is detected; yawed 120 deg away it is not; from
    behind its plane, facing it, it is not either (its markers face the other way)."""
    from onboard.course import load_bundled_course
    from onboard.gateframe import normal

    course = load_bundled_course("slalom", v2_geometry=True)
    g0 = course.gates[0]
    n = normal(g0.heading_rad)
    pose: dict[str, Any] = {"pos": tuple(np.array(g0.pivot_m) - 6.0 * n), "yaw": g0.heading_rad}
    listen_port = free_udp_port()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.05)
    stop = threading.Event()
    proc, _ready = camera_only(tmp_path, listen_port, sock.getsockname()[1],
                               extra=("--course", "slalom"))
    sender = threading.Thread(target=_autopilot_pose, args=(listen_port, stop, pose), daemon=True)
    sender.start()
    try:
        _seen_gates(sock, len(course.gates), 1.5)
        facing = _seen_gates(sock, len(course.gates), 1.0)
        pose["yaw"] = g0.heading_rad + math.radians(120.0)
        _seen_gates(sock, len(course.gates), 0.5)
        away = _seen_gates(sock, len(course.gates), 1.0)
        pose["pos"], pose["yaw"] = tuple(np.array(g0.pivot_m) + 3.0 * n), g0.heading_rad + math.pi
        _seen_gates(sock, len(course.gates), 0.5)
        behind = _seen_gates(sock, len(course.gates), 1.0)
    finally:
        stop.set()
        sender.join(2.0)
        finish(proc)
        sock.close()
    assert len(facing) >= 0.6 * RATE_HZ and len(away) >= 0.6 * RATE_HZ
    # the course's 5 % dropout: most frames, not every one
    assert sum(0 in s for s in facing) >= 0.8 * len(facing)
    assert not any(0 in s for s in away)
    assert behind and not any(0 in s for s in behind)

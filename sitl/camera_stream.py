"""Streams the synthetic camera (``sitl.camera``) over UDP at a fixed rate, in its own thread.

``mode="frames"`` sends one JPEG frame datagram per capture, ``mode="detections"`` one
detection datagram (the pixel-free path). Both render from the pose ``pose()`` gives (the
vehicle's actual yaw, and roll and pitch for a body-fixed camera), with every gate at its pose
and swing (``GateMotions.centres_m`` and ``rotations``: any heading and tilt).
``capture_time_s`` is the mock's clock at capture (``clock``, default the host
``time.monotonic()``: the mock and the daemon share that clock); the frame rate itself is paced
on the host clock. Faults: ``blackout`` sends nothing, ``garble`` sends the datagram with its
bytes scrambled (so the receiver's parser is exercised).
"""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable

import numpy as np

from onboard.course import Course
from sitl.world import GateMotions

log = logging.getLogger(__name__)


class CameraStreamer:
    def __init__(
        self,
        course: Course,
        gates: GateMotions,
        t0_s: float,
        pose: Callable[[], tuple[float, ...] | tuple[np.ndarray, float] | None],
        mode: str = "frames",
        host: str = "127.0.0.1",
        port: int = 5600,
        rate_hz: float = 20.0,
        seed: int = 0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if mode not in ("frames", "detections"):
            raise ValueError(f"mode: must be 'frames' or 'detections', got {mode!r}")
        if not 1.0 <= rate_hz <= 120.0:
            raise ValueError(f"rate_hz: must be in [1, 120], got {rate_hz}")
        from sitl.camera import CameraOptions, GateCamera

        self.camera = GateCamera(course, CameraOptions(seed=seed))
        self.course, self.gates, self.t0_s = course, gates, t0_s
        self.pose, self.mode = pose, mode
        self.clock = clock
        self.addr = (host, port)
        self.period_s = 1.0 / rate_hz
        self.blackout = False
        self.garble = False
        self.frames_sent = 0
        self.render_s_total = 0.0
        self._rng = np.random.default_rng(seed + 1)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if host.startswith("127."):
            # An unbound sender gets 0.0.0.0:ephemeral on its first send and would accept
            # datagrams from any interface (F20): to a loopback receiver, send from loopback.
            self._sock.bind((host, 0))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mock-camera", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)
        self._sock.close()

    def capture(self, frame_id: int) -> bytes | None:
        """One datagram for the current pose, or None when there is no pose yet."""
        from sitl.camera import encode_detection_datagram, encode_frame_datagram

        p = self.pose()
        if p is None:
            return None
        pos, yaw, *tilt = p  # (pos, yaw) or (pos, yaw, roll, pitch): a body-fixed camera
        roll, pitch = (float(tilt[0]), float(tilt[1])) if tilt else (0.0, 0.0)
        t_cap = self.clock()
        t_gate = t_cap - self.t0_s
        centres = self.gates.centres_m(t_gate)[0]
        rotations = self.gates.rotations(t_gate)[0]  # each gate's pose, its swing included
        if self.mode == "frames":
            angles = self.gates.angle_rad(t_gate)[0]
            jpeg = self.camera.render_jpeg(pos, yaw, centres, angles, roll, pitch, rotations)
            return encode_frame_datagram(frame_id, t_cap, jpeg)
        dets = self.camera.detections(pos, yaw, centres, self._rng, roll_rad=roll,
                                      pitch_rad=pitch, gate_rotations=rotations)
        return encode_detection_datagram(frame_id, t_cap, dets)

    def _run(self) -> None:
        next_t = time.monotonic()
        frame_id = 0
        while not self._stop.wait(max(0.0, next_t - time.monotonic())):
            next_t += self.period_s
            if time.monotonic() > next_t + self.period_s:
                next_t = time.monotonic() + self.period_s  # fell behind: skip, never burst
            if self.blackout:
                continue
            t = time.perf_counter()
            try:
                data = self.capture(frame_id)
            except Exception:  # a render failure must not take the autopilot down
                log.exception("camera: capture failed")
                continue
            self.render_s_total += time.perf_counter() - t
            if data is None:
                continue
            if self.garble:
                buf = np.frombuffer(data, dtype=np.uint8).copy()
                self._rng.shuffle(buf[4:])  # keep the magic so the receiver tries to parse it
                data = buf.tobytes()
            try:
                self._sock.sendto(data, self.addr)
            except OSError as e:
                log.debug("camera: send failed: %s", e)
            frame_id = (frame_id + 1) % 2**32
            self.frames_sent += 1

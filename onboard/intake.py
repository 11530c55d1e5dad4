"""Camera intake: a datagram (or an OpenCV frame) in, ``Measurement``s of gate centres out.

Sources (``camera.source``):

- ``udp-detections``: detections made elsewhere (``onboard.wire`` detection datagrams);
- ``udp-frames``: JPEG frames, decoded and detected here (ArUco) on a worker thread;
- ``opencv``: a local camera read through ``cv2.VideoCapture`` on the same worker.

Only the newest datagram is kept (``LatestDatagram``): a stale frame is worth nothing, and a
flood cannot queue up. Every datagram is accounted for, so that always
``datagrams_received == frames + bad_datagrams + datagrams_superseded + datagrams_unparsed``
(``unparsed``: still waiting or mid-parse when the camera stopped).

A capture stamp that cannot be ours (from the future, or more than 1 s old: another host's
clock) is replaced by arrival minus ``camera.latency_s``. Each detection is placed in the world
with the pose interpolated at its capture time, and with the attitude's roll and pitch unless
the camera is stabilised; a non-finite world point is counted and dropped. ``pending`` keeps
the newest measurement per gate until the next tick takes them.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import math
import time
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from onboard.config import CameraConfig
from onboard.counters import Counters, bounded_append
from onboard.course import Course
from onboard.detection import GateDetector, camera_to_world
from onboard.pipeline import Measurement
from onboard.telemetry import TelemetryCache
from onboard.wire import WireError, decode_jpeg, parse_detection_datagram, parse_frame_datagram

log = logging.getLogger("onboard.daemon")  # a part of the daemon: its log lines read as before

Found = list[tuple[int, np.ndarray]]  # (gate index, gate centre in the camera frame, m)


def _found(detections: Iterable[Any]) -> Found:
    """Detections (the detector's or the wire's: both have these two fields) as ``Found``."""
    return [(d.gate_index, d.centre_cam_m) for d in detections]


class LatestDatagram(asyncio.DatagramProtocol):
    """Keeps only the newest datagram (a stale frame is worth nothing: no growing queue)."""

    def __init__(self, clock: Callable[[], float], counters: Counters | None = None) -> None:
        self.latest: tuple[bytes, float] | None = None
        self.event = asyncio.Event()
        self.received = 0
        self._clock = clock
        self._counters = counters if counters is not None else Counters()

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.received += 1
        self._counters.datagrams_received += 1
        if self.latest is not None:
            self._counters.datagrams_superseded += 1  # a flood cannot queue up: counted, gone
        self.latest = (data, self._clock())
        self.event.set()


class Intake:
    def __init__(self, cam: CameraConfig, course: Course, detector: GateDetector | None,
                 telemetry: TelemetryCache, counters: Counters,
                 executor: concurrent.futures.Executor, clock: Callable[[], float]) -> None:
        self.cam = cam
        self.course = course
        self.detector = detector
        self.telemetry = telemetry
        self.counters = counters
        self.executor = executor
        self.clock = clock
        self.pending: dict[int, Measurement] = {}

    def take(self) -> list[Measurement]:
        """The measurements since the last call (the newest per gate)."""
        meas = list(self.pending.values())
        self.pending.clear()
        return meas

    def latency_s(self) -> float:
        return self.course.camera.latency_s if self.cam.latency_s is None else self.cam.latency_s

    async def run(self) -> None:
        if self.cam.source == "opencv":
            await self.run_opencv()
        else:
            await self.run_udp()

    async def run_udp(self) -> None:
        loop = asyncio.get_running_loop()
        transport, proto = await loop.create_datagram_endpoint(
            lambda: LatestDatagram(self.clock, self.counters),
            local_addr=(self.cam.bind, self.cam.port))
        parsing = False
        try:
            while True:
                await proto.event.wait()
                proto.event.clear()
                if proto.latest is None:
                    continue
                data, arrival_s = proto.latest
                proto.latest = None
                parsing = True
                await self.handle_datagram(data, arrival_s)
                parsing = False
        finally:
            transport.close()  # reads stop here: nothing arrives after the count below
            self.counters.datagrams_unparsed += int(proto.latest is not None) + int(parsing)

    async def handle_datagram(self, data: bytes, arrival_s: float) -> None:
        t0 = time.perf_counter_ns()
        try:
            if self.cam.source == "udp-frames":
                msg = parse_frame_datagram(data)
                # Decode and ArUco off the loop thread (OpenCV releases the GIL): a tick is
                # never delayed by a frame.
                found = await asyncio.get_running_loop().run_in_executor(
                    self.executor, self.detect_jpeg, msg.jpeg)
            else:
                dmsg = parse_detection_datagram(data, len(self.course.gates))
                msg = dmsg  # type: ignore[assignment]
                found = _found(dmsg.detections)
        except WireError as e:
            self.counters.bad_datagrams += 1
            br = self.counters.bad_by_reason
            br[e.reason] = br.get(e.reason, 0) + 1
            log.debug("datagram dropped: %s", e)
            return
        self.counters.frames += 1
        capture_s = msg.capture_time_s
        if capture_s > arrival_s + 0.01 or capture_s < arrival_s - 1.0:
            # Not our clock (another host) or absurd: fall back to arrival minus the latency.
            capture_s = arrival_s - self.latency_s()
        self.add_measurements(capture_s, found)
        bounded_append(self.counters.detect_us, (time.perf_counter_ns() - t0) / 1e3)

    def detect_jpeg(self, jpeg: bytes) -> Found:
        assert self.detector is not None
        return _found(self.detector.detect(decode_jpeg(jpeg)))

    def add_measurements(self, capture_s: float, found: Found) -> None:
        if not found:
            return
        pose = self.telemetry.poses.at(capture_s)
        if pose is None:
            return
        pos, _, yaw = pose
        roll = pitch = 0.0
        if not self.cam.stabilised:
            roll, pitch = self.telemetry.roll_rad, self.telemetry.pitch_rad
        # Plain floats: the numpy helpers cost more than the maths for one or two gates.
        world = camera_to_world([c for _, c in found], self.course.camera, pos, yaw, roll, pitch)
        for (gi, _), (z, rng) in zip(found, world, strict=True):
            if not (math.isfinite(z[0]) and math.isfinite(z[1]) and math.isfinite(z[2])):
                self.counters.detections_nonfinite += 1
                continue
            self.counters.detections += 1
            self.pending[int(gi)] = Measurement(
                int(gi), float(capture_s), (float(z[0]), float(z[1]), float(z[2])), float(rng))

    async def run_opencv(self) -> None:
        import cv2

        dev: int | str = int(self.cam.device) if self.cam.device.isdigit() else self.cam.device
        cap = cv2.VideoCapture(dev)
        loop = asyncio.get_running_loop()
        try:
            while True:
                ok, frame = await loop.run_in_executor(self.executor, cap.read)
                arrival = self.clock()
                if not ok:
                    await asyncio.sleep(0.05)
                    continue
                assert self.detector is not None
                dets = await loop.run_in_executor(self.executor, self.detector.detect, frame)
                self.counters.frames += 1
                self.add_measurements(arrival - self.latency_s(), _found(dets))
        finally:
            cap.release()

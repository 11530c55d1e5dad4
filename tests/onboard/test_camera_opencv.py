"""The ``opencv`` camera source (``cv2.VideoCapture``) end to end through the daemon's own
reader, on a video file rendered by the synthetic camera: every frame read, decoded, detected
and placed in the world where the gate is. A camera device is the same code with an index."""

from __future__ import annotations

import asyncio
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from onboard import daemon
from onboard.config import CameraConfig, load_config
from sitl.camera import CameraOptions, GateCamera

N_FRAMES = 12
ROD_M = 2.5
POS_M = np.array([3.0, 0.0, -2.5])  # 5 m before gate 1 (its pivot at x = 8 m)


def _video(path: Path) -> np.ndarray:
    """A still scene, N_FRAMES long, as MJPG in AVI (OpenCV's own writer, no ffmpeg needed).
    Returns the true gate centres."""
    d = daemon.Daemon(load_config(None))
    course = d.load().course
    pivots = np.array([g.pivot_m for g in course.gates])
    centres = pivots + ROD_M * np.array([0.0, 0.0, -1.0])
    cam = GateCamera(course, CameraOptions(noise_std=2.0, seed=1))
    c = course.camera
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20.0,
                             (c.width_px, c.height_px))
    if not writer.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG/AVI")
    for _ in range(N_FRAMES):
        img = cam.render(POS_M, 0.0, centres, np.zeros(len(course.gates)))
        writer.write(img if img.ndim == 3 else cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    writer.release()
    return centres


def test_opencv_source_reads_detects_and_places_every_frame(tmp_path: Path) -> None:
    video = tmp_path / "gates.avi"
    centres = _video(video)
    cfg = load_config(None)
    cfg = replace(cfg, camera=CameraConfig(source="opencv", device=str(video)))
    d = daemon.Daemon(cfg)
    d.load()
    now = time.monotonic()
    for k in range(200):  # the vehicle sat still at POS_M for the last 10 s
        d.telemetry.poses.add(now - 10.0 + 0.05 * k, POS_M, np.zeros(3), 0.0)

    async def read_all() -> None:
        task = asyncio.create_task(d.intake.run_opencv())
        t_end = time.monotonic() + 10.0
        while d.counters.frames < N_FRAMES and time.monotonic() < t_end:
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.2)  # past the end of the file: no phantom frames
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    try:
        asyncio.run(read_all())
    finally:
        d.executor.shutdown(wait=True)
    assert d.counters.frames == N_FRAMES
    assert d.counters.detections >= N_FRAMES  # gate 1 in every frame (gate 2 too, mostly)
    near, far = d.intake.pending[0], d.intake.pending[1]
    assert np.linalg.norm(np.asarray(near.z_world_m) - centres[0]) < 0.05  # 5 m: within 5 cm
    assert np.linalg.norm(np.asarray(far.z_world_m) - centres[1]) < 0.3  # 13 m: within 30 cm

"""Vision pipeline latency: render, JPEG encode/decode, ArUco detection and solvePnP, at 640x480
and 320x240. Prints a Markdown table (median and p99 in microseconds). Not a test.

    .venv/bin/python tests/benchmarks/vision_latency.py [--frames 300]
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Callable

import cv2
import numpy as np

from onboard.course import Course, load_course
from onboard.detection import DetectorOptions, GateDetector
from onboard.wire import decode_jpeg
from sitl.camera import CameraOptions, GateCamera, encode_jpeg


def _scaled(course: Course, scale: float) -> Course:
    c = course.camera
    cam = dataclasses.replace(
        c,
        width_px=round(c.width_px * scale),
        height_px=round(c.height_px * scale),
        fx_px=c.fx_px * scale,
        fy_px=c.fy_px * scale,
        cx_px=c.cx_px * scale,
        cy_px=c.cy_px * scale,
    )
    return dataclasses.replace(course, camera=cam)


def _time(fn: Callable[[int], object], n: int) -> np.ndarray:
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter_ns()
        fn(i)
        out[i] = (time.perf_counter_ns() - t0) / 1e3
    return out


def _poses(n: int) -> list[tuple[np.ndarray, float, np.ndarray, np.ndarray]]:
    """An approach from 6 m to 2.5 m in front of gate 0, swinging, slightly off-axis."""
    rng = np.random.default_rng(0)
    poses = []
    pivots = np.array([[8.0, 0.0, 0.0], [16.0, 0.0, 0.0]])
    for i in range(n):
        ang = 0.3 * np.sin(np.array([0.7, 0.5]) * i * 0.05 + np.array([0.0, 1.0]))
        centres = pivots + 2.5 * np.stack([np.zeros(2), np.sin(ang), -np.cos(ang)], axis=1)
        x = 2.0 + 3.5 * i / max(n - 1, 1)
        pos = np.array([x, rng.uniform(-0.3, 0.3), -2.5 + rng.uniform(-0.3, 0.3)])
        poses.append((pos, float(rng.uniform(-0.1, 0.1)), centres, ang))
    return poses


def bench(scale: float, n: int) -> list[tuple[str, np.ndarray]]:
    course = _scaled(load_course(), scale)
    cam = GateCamera(course, CameraOptions(noise_std=2.0))
    poses = _poses(n)
    grays = [cam.render(*p, grey=True) for p in poses]
    jpegs = [encode_jpeg(g, 80) for g in grays]
    decoded = [decode_jpeg(j) for j in jpegs]
    default = GateDetector(course, DetectorOptions())
    # OpenCV's default parameters, for comparison with the tuned ones.
    sweep = GateDetector(course, DetectorOptions())
    sweep._detectors = [
        cv2.aruco.ArucoDetector(
            cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), cv2.aruco.DetectorParameters()
        )
    ]
    markers = [default.detect_markers(d) for d in decoded]
    found = sum(1 for m in markers if sum(1 for k in m if k < 4) >= 2)

    def solve(i: int) -> None:
        m = markers[i]
        by_gate: dict[int, list[int]] = {}
        for mid in sorted(m):
            by_gate.setdefault(default._gate_of_marker[mid], []).append(mid)
        for gi, mids in by_gate.items():
            default._solve_gate(gi, mids, m)

    rows = [
        ("render (grey)", _time(lambda i: cam.render(*poses[i], grey=True), n)),
        ("render + BGR (render())", _time(lambda i: cam.render(*poses[i]), n)),
        ("JPEG encode q80", _time(lambda i: encode_jpeg(grays[i], 80), n)),
        ("JPEG decode (decode_jpeg)", _time(lambda i: decode_jpeg(jpegs[i]), n)),
        ("ArUco, OpenCV default parameters", _time(lambda i: sweep.detect_markers(decoded[i]), n)),
        (
            "ArUco, tuned (DetectorOptions())",
            _time(lambda i: default.detect_markers(decoded[i]), n),
        ),
        ("solvePnP, all gates of a frame", _time(solve, n)),
        ("detect() = ArUco + solvePnP", _time(lambda i: default.detect(decoded[i]), n)),
        ("mock side: render_jpeg()", _time(lambda i: cam.render_jpeg(*poses[i]), n)),
        (
            "onboard side: decode + detect",
            _time(lambda i: default.detect(decode_jpeg(jpegs[i])), n),
        ),
    ]
    size = np.array([len(j) for j in jpegs])
    print(
        f"{course.camera.width_px}x{course.camera.height_px}: JPEG {int(np.median(size))} bytes "
        f"median, {size.max()} max; gate 0 found (>= 2 markers) in {found}/{n} frames"
    )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    args = ap.parse_args()
    cv2.setNumThreads(1)  # what the daemon gets on a shared companion computer
    results = {s: bench(s, args.frames) for s in (1.0, 0.5)}
    print()
    print("| stage (µs) | 640x480 median | 640x480 p99 | 320x240 median | 320x240 p99 |")
    print("|---|---:|---:|---:|---:|")
    for k, (name, t640) in enumerate(results[1.0]):
        t320 = results[0.5][k][1]
        print(
            f"| {name} | {np.median(t640):.0f} | {np.percentile(t640, 99):.0f} | "
            f"{np.median(t320):.0f} | {np.percentile(t320, 99):.0f} |"
        )


if __name__ == "__main__":
    main()

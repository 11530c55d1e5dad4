"""CPU use of the mock PX4 process (``kfrl-sitl``), camera off and on, with a 20 Hz setpoint
stream from a pymavlink client (what MAVSDK sends). Prints a table; not a timed assertion.

    .venv/bin/python tests/benchmarks/mock_cpu.py [--seconds 10]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

REPO = Path(__file__).resolve().parents[2]
CLK_TCK = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # utime + stime


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def measure(extra: list[str], seconds: float) -> tuple[float, int, list[float]]:
    """CPU fraction of one core, MAVLink datagrams received, LOCAL_POSITION_NED arrival times."""
    api_port = _free_port(socket.SOCK_DGRAM)
    api = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    api.bind(("127.0.0.1", api_port))
    api.settimeout(0.01)
    cam = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cam.bind(("127.0.0.1", 0))
    cam.setblocking(False)
    with tempfile.TemporaryDirectory() as d:
        ready = Path(d) / "ready.json"
        proc = subprocess.Popen(
            [sys.executable, "-m", "sitl.cli", "--api-port", str(api_port), "--ready-file",
             str(ready), "--camera-port", str(cam.getsockname()[1]), *extra],
            cwd=REPO, env=dict(os.environ, PYTHONPATH=str(REPO)),
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            while not ready.exists():
                time.sleep(0.05)
            info = json.loads(ready.read_text())
            tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=195)
            rx = mavlink.MAVLink(None)
            lpn_t: list[float] = []
            dest = ("127.0.0.1", info["mavlink_port"])
            time.sleep(1.0)  # let imports and the first frames settle
            api.setblocking(False)
            with contextlib.suppress(BlockingIOError):
                while True:  # drop what queued up meanwhile, or it counts as a burst
                    api.recv(4096)
            api.settimeout(0.01)
            c0, t0 = _cpu_s(proc.pid), time.monotonic()
            n_rx, next_sp = 0, t0
            while time.monotonic() - t0 < seconds:
                if time.monotonic() >= next_sp:
                    msg = tx.set_position_target_local_ned_encode(
                        0, 1, 1, 1, 2503, 0, 0, 0, 0.5, 0, 0, 0, 0, 0, 0, 0)
                    api.sendto(msg.pack(tx), dest)
                    next_sp += 0.05
                try:
                    data = api.recv(4096)
                    n_rx += 1
                    for m in rx.parse_buffer(data) or []:
                        if m.get_type() == "LOCAL_POSITION_NED":
                            lpn_t.append(time.monotonic())
                except TimeoutError:
                    pass
                try:
                    while True:
                        cam.recv(70_000)
                except BlockingIOError:
                    pass
            cpu = (_cpu_s(proc.pid) - c0) / (time.monotonic() - t0)
        finally:
            proc.terminate()
            proc.wait(10)
    api.close()
    cam.close()
    return cpu, n_rx, lpn_t


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0)
    args = ap.parse_args()
    rows = [
        ("camera off, ATTITUDE 100 Hz", []),
        ("camera off, ATTITUDE 50 Hz", ["--attitude-rate-hz", "50"]),
        ("camera detections 20 Hz", ["--camera", "detections"]),
        ("camera frames 20 Hz 640x480", ["--camera", "frames"]),
    ]
    print(f"{'configuration':<32} {'CPU % of one core':>18} {'MAVLink msgs/s':>15} "
          f"{'LPN Hz':>7} {'LPN gap p50/p99 ms':>19}")
    for name, extra in rows:
        cpu, n, lpn_t = measure(extra, args.seconds)
        gaps = np.diff(lpn_t) * 1e3
        hz = (len(lpn_t) - 1) / (lpn_t[-1] - lpn_t[0]) if len(lpn_t) > 1 else float("nan")
        p50, p99 = (np.percentile(gaps, [50, 99]) if gaps.size else (float("nan"),) * 2)
        print(f"{name:<32} {cpu * 100:>18.1f} {n / args.seconds:>15.0f} {hz:>7.2f} "
              f"{p50:>9.1f} / {p99:<7.1f}")


if __name__ == "__main__":
    main()

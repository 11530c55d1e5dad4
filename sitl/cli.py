"""``kfrl-sitl``: the mocked PX4 (MAVLink on UDP) with the gate world, camera and control port.

    kfrl-sitl --api-port 14540 --control-port 0 --ready-file /tmp/mock.json --out runs/sitl
    kfrl-sitl --camera-only --listen udpin:127.0.0.1:14550 --camera frames

The ready file (JSON, written atomically once every socket is bound) names the chosen ports:
``{"pid", "sysid", "mavlink_port", "api_port", "gcs_port", "control_port", "camera",
"camera_port", "t0_monotonic_s"}``. SIGINT/SIGTERM stop the mock cleanly and write ``--out``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from sitl.world import load_sitl_course, sample_gates

log = logging.getLogger(__name__)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="kfrl-sitl", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--api-port", type=int, default=14540, help="MAVSDK's udpin port")
    p.add_argument("--gcs-port", type=int, default=None, help="also stream to this port")
    p.add_argument("--host", default="127.0.0.1", help="client host and bind address")
    p.add_argument("--bind", type=int, default=0, help="the mock's own UDP port (0 = ephemeral)")
    p.add_argument("--sysid", type=int, default=1)
    p.add_argument("--params", type=Path, default=None, help="QGC .params file to boot with")
    p.add_argument("--course", default=None,
                   help="course: a bundled name (thesis, slalom, loop) or a TOML path, any gate "
                        "pose (default: the bundled v1 thesis course)")
    p.add_argument("--seed", type=int, default=0, help="seed of the gate swing")
    p.add_argument("--omega", type=float, default=None, help="fix the gates' swing rad/s")
    p.add_argument("--static-gates", action="store_true")
    p.add_argument("--attitude-rate-hz", type=float, default=100.0)
    p.add_argument("--control-port", type=int, default=0, help="JSON-lines control, 0 = ephemeral")
    p.add_argument("--ready-file", type=Path, default=None)
    p.add_argument("--out", type=Path, default=None, help="ground-truth directory, at exit")
    p.add_argument("--camera", choices=("frames", "detections", "off"), default="off")
    p.add_argument("--camera-port", type=int, default=5600)
    p.add_argument("--camera-rate-hz", type=float, default=20.0)
    p.add_argument("--camera-only", action="store_true",
                   help="no autopilot: render from the pose an existing autopilot reports")
    p.add_argument("--listen", default="udpin:127.0.0.1:14550",
                   help="--camera-only: pymavlink URL of the autopilot's telemetry (the "
                        "autopilot is --sysid, component 1; everything else is ignored)")
    p.add_argument("--camera-stabilised", choices=("true", "false"), default="true",
                   help="--camera-only: true = a level camera (gimbal), rendered by yaw only; "
                        "false = fixed to the body, rendered with roll and pitch too (the "
                        "daemon's camera.stabilised must say the same)")
    p.add_argument("--signing-key", type=Path, default=None,
                   help="PX4 signing key file (32-byte key + timestamp, see docs/sitl.md); "
                        "with a key, unsigned commands are ignored")
    p.add_argument("--duration-s", type=float, default=None, help="stop after this long")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def _write_ready(path: Path | None, info: dict[str, Any]) -> None:
    print(json.dumps(info), flush=True)
    if path is None:
        return
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(info))
    os.replace(tmp, path)  # atomic: a reader never sees half a file


def _install_signals(stop: threading.Event) -> None:
    def handler(signum: int, _frame: Any) -> None:
        log.info("signal %d: stopping", signum)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def _run_mock(args: argparse.Namespace) -> int:
    from sitl.control import ControlServer
    from sitl.mock_px4 import MockConfig, MockPX4

    cfg = MockConfig(
        api_port=args.api_port, gcs_port=args.gcs_port, host=args.host, bind_port=args.bind,
        sysid=args.sysid, params_path=args.params, course_path=args.course, seed=args.seed,
        omega_rad_s=args.omega, static_gates=args.static_gates,
        attitude_rate_hz=args.attitude_rate_hz, out_dir=args.out, camera=args.camera,
        camera_port=args.camera_port, camera_rate_hz=args.camera_rate_hz,
        signing_key_path=args.signing_key,
    )
    mock = MockPX4(cfg)
    server = ControlServer(mock.control, args.control_port, cfg.host).start()
    stop = threading.Event()
    _install_signals(stop)
    mock.start()
    _write_ready(args.ready_file, {
        "pid": os.getpid(), "sysid": cfg.sysid, "mavlink_port": mock.mavlink_port,
        "api_port": cfg.api_port, "gcs_port": cfg.gcs_port, "control_port": server.port,
        "camera": cfg.camera, "camera_port": cfg.camera_port, "t0_monotonic_s": mock.t0_s,
        "signing": mock.signing.enabled,
    })
    deadline = None if args.duration_s is None else time.monotonic() + args.duration_s
    while not stop.wait(0.1) and not mock.stopped:
        if deadline is not None and time.monotonic() > deadline:
            break
    mock.stop()
    server.stop()
    return 0


def _run_camera_only(args: argparse.Namespace) -> int:
    """Render the gates from the pose the autopilot ``--sysid`` reports (sitl.camera_only)."""
    from pymavlink import mavutil

    from sitl.camera_only import PoseSource, read_loop
    from sitl.camera_stream import CameraStreamer

    if args.camera == "off":
        print("kfrl-sitl: --camera-only needs --camera frames or detections", file=sys.stderr)
        return 2
    course = load_sitl_course(args.course)
    gates = sample_gates(course, np.random.default_rng(args.seed), 1,
                         dynamic=not args.static_gates, omega_rad_s=args.omega)
    t0 = time.monotonic()
    # A ground station's identity (255/190) by default: it asks for streams, never commands.
    conn = mavutil.mavlink_connection(args.listen, dialect="common", source_system=255,
                                      source_component=190)
    source = PoseSource(conn, args.sysid, args.camera_rate_hz,
                        stabilised=args.camera_stabilised == "true")
    streamer = CameraStreamer(course, gates, t0, source.pose, args.camera, args.host,
                              args.camera_port, args.camera_rate_hz, args.seed)
    stop = threading.Event()
    _install_signals(stop)
    streamer.start()
    _write_ready(args.ready_file, {"pid": os.getpid(), "camera": args.camera,
                                   "camera_port": args.camera_port, "t0_monotonic_s": t0,
                                   "sysid": args.sysid})
    deadline = None if args.duration_s is None else time.monotonic() + args.duration_s
    read_loop(conn, source, lambda: not stop.is_set() and (
        deadline is None or time.monotonic() < deadline))
    streamer.stop()
    conn.close()
    print(f"kfrl-sitl: camera-only: {streamer.frames_sent} frames sent, {source.stale_frames} "
          f"skipped on a stale pose, {source.foreign} messages from other systems ignored, "
          f"{source.requests_sent} SET_MESSAGE_INTERVAL requests", file=sys.stderr, flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        return _run_camera_only(args) if args.camera_only else _run_mock(args)
    except (ValueError, OSError) as e:
        print(f"kfrl-sitl: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

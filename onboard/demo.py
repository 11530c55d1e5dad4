"""``python -m onboard.demo`` (``make demo``): fly the bundled policy through the mock PX4.

Starts ``python -m sitl.cli`` as a subprocess (free loopback ports, camera frames on, a seed per
run), flies ``onboard/data/policy.onnx`` (its manifest beside it) with the daemon in this process,
prints progress (connected, armed, offboard, gate k passed at t, hold/landed) and a summary:
gates passed, flight time, miss distances from the mock's ground truth, latency p50/p99. The
flight log (JSON lines and ``flight.ulg``), the mock's ground truth and the plot (matplotlib with
the ``plot`` extra, else OpenCV) land in ``--out`` (default ``runs/demo``).

``--course NAME`` (``make demo COURSE=slalom``) flies a bundled course (``onboard/data/courses``)
or a course file: the mock and the daemon both get it. ``thesis``, the default, is today's demo
on the default course. A course that needs v2 geometry (static gates, headings, tilts) flies a
contract-v2 policy, ``onboard/data/policy_v2.onnx``.

No trained policy bundled yet? ``--pursuit`` (or the automatic fallback) flies
``onboard/data/pursuit.onnx`` (v2: ``pursuit_v2.onnx``), a baseline whose action is obs[0:3] (fly
at the predicted gate centre; v2: in the target gate's frame), pre-built by
``tests/onboard/pursuit_model.py`` (which needs the ``onnx`` package, a training and test
dependency; the demo and the daemon never do).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from onboard.config import CameraConfig, FlightConfig, LinkConfig, PlanConfig, load_config
from onboard.plot import plot
from onboard.ulog import ULOG_NAME

log = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parent.parent


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def control_call(port: int, cmd: str, timeout_s: float = 5.0, **args: Any) -> Any:
    """One request to the mock's JSON-lines control port (``onboard`` may not import ``sitl``,
    so this is the few lines of ``sitl.control.MockControl`` the demo needs)."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as s:
        s.sendall(json.dumps({"cmd": cmd, "args": args}).encode() + b"\n")
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    reply = json.loads(buf)
    if not reply.get("ok"):
        raise RuntimeError(f"mock refused {cmd}: {reply.get('error')}")
    return reply.get("result")


class Mock:
    """``python -m sitl.cli`` as a child process; stop() terminates, waits, kills."""

    def __init__(self, out_dir: Path, seed: int = 0, camera: str = "frames",
                 extra: list[str] | None = None) -> None:
        self.out_dir = out_dir
        self.api_port = free_udp_port()
        self.camera_port = free_udp_port()
        self.ready_file = out_dir / "mock_ready.json"
        out_dir.mkdir(parents=True, exist_ok=True)
        self.ready_file.unlink(missing_ok=True)
        cmd = [sys.executable, "-m", "sitl.cli", "--api-port", str(self.api_port),
               "--control-port", "0", "--ready-file", str(self.ready_file),
               "--camera", camera, "--camera-port", str(self.camera_port),
               "--seed", str(seed), "--out", str(out_dir / "sitl"), *(extra or [])]
        self._stderr = (out_dir / "mock_stderr.log").open("wb")
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=self._stderr)
        self.ready: dict[str, Any] = {}

    def wait_ready(self, timeout_s: float = 20.0) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"mock exited with {self.proc.returncode}; see "
                                   f"{self.out_dir / 'mock_stderr.log'}")
            if self.ready_file.exists():
                try:
                    self.ready = json.loads(self.ready_file.read_text())
                    return self.ready
                except json.JSONDecodeError:
                    pass  # written atomically, but be tolerant
            time.sleep(0.05)
        raise TimeoutError(f"mock not ready within {timeout_s} s")

    @property
    def control_port(self) -> int:
        return int(self.ready["control_port"])

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        self._stderr.close()


def flight_config(api_port: int, camera_port: int, model: Path | None, out_dir: Path,
                  source: str = "udp-frames", base: FlightConfig | None = None,
                  **plan: Any) -> FlightConfig:
    cfg = base or load_config(None)
    return replace(
        cfg,
        link=LinkConfig(url=f"udpin://127.0.0.1:{api_port}", autopilot_sysid=1),
        camera=CameraConfig(source=source, bind="127.0.0.1", port=camera_port),
        model_path=model,
        plan=replace(cfg.plan, **plan) if plan else PlanConfig(after_last_gate="land"),
        log_dir=out_dir,
    )


def miss_distances(truth: dict[str, Any]) -> list[float]:
    """Per forward gate pass, the distance from the true gate centre (mock ground truth)."""
    return [float(g["miss_m"]) for g in truth.get("gate_passes", []) if g.get("direction", 1) > 0]


def demo_course(name: str) -> tuple[Path | None, bool]:
    """``--course``: (the course file for the mock and the daemon, None for the default course;
    whether it needs v2 geometry). ``thesis`` is the default course (today's demo)."""
    from onboard.course import bundled_course_names, load_course

    if name == "thesis":
        return None, False
    path = Path(name)
    if name in bundled_course_names():
        path = Path(__file__).resolve().parent / "data" / "courses" / f"{name}.toml"
    return path, bool(load_course(path, v2_geometry=True).v2_features())


def demo_model(data: Path, v2: bool, pursuit: bool) -> Path:
    """The bundled policy for the course's contract, or the pursuit baseline (``--pursuit``, or
    when no trained policy is bundled)."""
    trained, baseline = ("policy_v2.onnx", "pursuit_v2.onnx") if v2 else ("policy.onnx", "pursuit.onnx")
    if pursuit or not (data / trained).exists():
        if not pursuit:
            print(f"{data / trained} not found: flying the pursuit baseline instead")
        return data / baseline
    return data / trained


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m onboard.demo", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/demo"))
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--model", type=Path, default=None, help="default: onboard/data/policy.onnx")
    p.add_argument("--pursuit", action="store_true", help="fly the pursuit baseline model")
    p.add_argument("--camera", choices=("frames", "detections"), default="frames")
    p.add_argument("--course", default="thesis",
                   help="a bundled course name (thesis, slalom, loop) or a course file")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from onboard import daemon

    out = a.out.resolve()
    data = Path(__file__).resolve().parent / "data"
    course_file, v2 = demo_course(a.course)
    model = a.model or demo_model(data, v2, a.pursuit)
    mock = Mock(out, seed=a.seed, camera=a.camera,
                extra=None if course_file is None else ["--course", str(course_file)])
    try:
        ready = mock.wait_ready()
        source = "udp-frames" if a.camera == "frames" else "udp-detections"
        cfg = replace(flight_config(ready["api_port"], mock.camera_port, model, out, source),
                      course_file=course_file)
        t0 = time.monotonic()
        code, d = daemon.run(cfg, log_dir=out / "flight",
                             progress=lambda m: print(f"[{time.monotonic() - t0:6.2f} s] {m}",
                                                      flush=True))
        try:
            truth = control_call(mock.control_port, "ground_truth")
        except Exception as e:  # the summary is still useful without the mock's view
            truth = {}
            print(f"(no ground truth from the mock: {e})")
    finally:
        mock.stop()
    s = d.summary(code)
    lat = s["latency"]
    print("\n=== summary ===")
    print(f"exit code        {code} ({d.exit_reason or 'ok'})")
    print(f"gates passed     {len(s['gates_passed'])}/{s['n_gates']} "
          f"at t = {[round(g['t_s'], 2) for g in s['gates_passed']]} s")
    if d.flight_t0_s is not None and s["gates_passed"]:
        print(f"flight time      {s['gates_passed'][-1]['t_s']:.2f} s (offboard to last gate)")
    print(f"miss distances   {[round(x, 3) for x in miss_distances(truth)]} m (ground truth)")
    print(f"tick latency     p50 {lat['tick_us']['p50']:.0f} us, "
          f"p99 {lat['tick_us']['p99']:.0f} us")
    print(f"detect latency   p50 {lat['detect_us']['p50']:.0f} us, "
          f"p99 {lat['detect_us']['p99']:.0f} us")
    print(f"tick interval    p50 {lat['interval_ms']['p50']:.2f} ms, "
          f"p99 {lat['interval_ms']['p99']:.2f} ms")
    print(f"log              {d.log_dir}")
    ulg = d.log_dir / ULOG_NAME
    print(f"ulog             {ulg if ulg.exists() else '(not written: see the warning above)'}")
    try:
        print(f"plot             {plot(d.log_dir)}")
    except Exception as e:
        print(f"plot failed: {e}")
    (out / "truth.json").write_text(json.dumps(truth, indent=2, default=str))
    return 0 if code == 0 and len(s["gates_passed"]) == s["n_gates"] else 1


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())

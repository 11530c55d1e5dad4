"""Acceptance benchmark: N randomised flights of the daemon through the mock; prints the rate.

Each flight: a fresh mock (``python -m sitl.cli``, its own seed: gate rods, amplitudes, phases and
swing rates drawn from the course's ranges), a random start on the ground inside the course's
start box and a random take-off altitude inside its z range, then the full daemon (real MAVSDK,
camera frames + ArUco by default). A flight passes when the mock's ground truth shows a forward
pass through the opening of every gate; "reached" additionally needs each pass within the
course's ``reach_radius_m`` of the true centre (the thesis' criterion). ``--course`` flies a
bundled course (thesis, slalom, loop) or a file: for a v2 course the ground truth judges each pass
along the gate's normal, and the default model is onboard/data/policy_v2.onnx (contract v2). A
flight that ends in a ground-truth collision (an off-centre or backward crossing of the target,
the world box) does not pass.

    .venv/bin/python tests/benchmarks/flight_success.py --flights 20 [--model M | --pursuit]
    .venv/bin/python tests/benchmarks/flight_success.py --flights 20 --course slalom
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from onboard import daemon
from onboard.course import load_course
from onboard.demo import Mock, demo_course, demo_model, flight_config
from sitl.control import MockControl

DATA = Path(__file__).resolve().parents[2] / "onboard" / "data"


def one_flight(out: Path, seed: int, model: Path, camera: str, course_file: Path | None) -> dict:
    course = load_course(course_file, v2_geometry=True)
    rng = np.random.default_rng(seed)
    lo, hi = np.array(course.start.random.min_m), np.array(course.start.random.max_m)
    start = rng.uniform(lo, hi)
    extra = ["--course", str(course_file)] if course_file is not None else None
    mock = Mock(out, seed=seed, camera=camera, extra=extra)
    try:
        ready = mock.wait_ready()
        with MockControl(mock.control_port) as ctl:
            ctl.reset(position_m=[float(start[0]), float(start[1]), 0.0])
        source = "udp-frames" if camera == "frames" else "udp-detections"
        cfg = flight_config(ready["api_port"], mock.camera_port, model, out, source,
                            after_last_gate="hold", takeoff_alt_m=float(-start[2]))
        cfg = replace(cfg, timeouts=replace(cfg.timeouts, flight_s=60.0), course_file=course_file)
        code, d = daemon.run(cfg, log_dir=out / "log")
        with MockControl(mock.control_port) as ctl:
            truth = ctl.ground_truth()
    finally:
        mock.stop()
    # Each gate's pass: its first crossing along the normal within the reach radius... or, if it
    # never had one, its first forward crossing (an off-centre one, the flight's failure). A
    # crossing of a gate's plane far from the gate (the loop's way out crosses gate 5's plane
    # 11-14 m from it) is not that gate's pass.
    passes: dict[int, dict] = {}
    for p in truth["gate_passes"]:
        if p.get("outcome", "passed") == "passed" and p["gate_index"] not in passes:
            passes[p["gate_index"]] = p
    for p in truth["gate_passes"]:
        if p["direction"] > 0 and p["gate_index"] not in passes:
            passes[p["gate_index"]] = p
    n = len(course.gates)
    # Collisions after the last gate's pass (the way out) do not undo the course.
    t_done = max((p["t_s"] for p in passes.values()), default=float("inf"))
    crashed = [c for c in truth["collisions"] if len(passes) < n or c["t_s"] <= t_done]
    ok = (len(passes) == n and all(p["inside_opening"] for p in passes.values())
          and not crashed)
    reached = ok and all(p["reached"] for p in passes.values())
    s = d.summary(code)
    return {"seed": seed, "code": code, "reason": d.exit_reason, "ok": ok, "reached": reached,
            "miss_m": [round(passes[k]["miss_m"], 3) if k in passes else None for k in range(n)],
            "start": [round(float(x), 2) for x in start],
            "t_last_gate_s": s["gates_passed"][-1]["t_s"] if s["gates_passed"] else None}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--flights", type=int, default=20)
    p.add_argument("--seed0", type=int, default=1000)
    p.add_argument("--model", type=Path, default=None,
                   help="default: the bundled policy onboard/data/policy.onnx")
    p.add_argument("--pursuit", action="store_true",
                   help="fly the pursuit baseline (action = obs[0:3]) instead")
    p.add_argument("--camera", choices=("frames", "detections"), default="frames")
    p.add_argument("--course", default="thesis",
                   help="a bundled course (thesis, slalom, loop) or a course file")
    a = p.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="kfrl-success-"))
    course_file, v2 = demo_course(a.course)
    model = a.model or demo_model(DATA, v2, a.pursuit)
    rows = []
    print(f"course {a.course}, model {model}, camera {a.camera}, logs in {tmp}")
    print(f"{'seed':>6} {'exit':>4} {'pass':>5} {'reach':>5} {'miss_m':>16} {'t_s':>6}  start")
    for k in range(a.flights):
        r = one_flight(tmp / f"f{k:02d}", a.seed0 + k, model, a.camera, course_file)
        rows.append(r)
        t = f"{r['t_last_gate_s']:.2f}" if r["t_last_gate_s"] is not None else "-"
        print(f"{r['seed']:>6} {r['code']:>4} {r['ok']!s:>5} {r['reached']!s:>5} "
              f"{r['miss_m']!s:>16} {t:>6}  {r['start']} {r['reason']}", flush=True)
    n_ok = sum(r["ok"] for r in rows)
    n_reached = sum(r["reached"] for r in rows)
    misses = [m for r in rows for m in r["miss_m"] if m is not None]
    print(f"\nevery gate through the opening: {n_ok}/{len(rows)}; every gate within reach radius: "
          f"{n_reached}/{len(rows)}; miss p50 {np.median(misses):.3f} m, max {max(misses):.3f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Ground truth for a flight against a real PX4 SITL (SIH): PX4's own position vs the rendered gates.

Used by ``scripts/px4_sitl.sh``; run from the repository root (``python scripts/px4_ground_truth.py``).

    record   --port 14550 --forward 127.0.0.1:P --out trajectory.csv
    analyse  --trajectory trajectory.csv --camera-ready camera_ready.json --seed S --out gt.json
    table    gt1.json gt2.json ...
    course   --course NAME|FILE [--model PATH]    (prints the course file, the model)
    config   --out flight.toml --camera-port P [--course-file F --model M]  (the daemon's config)
    yaw      --log-dir DIR                         (PX4's yaw vs the daemon's yaw setpoint)
    ports-free 14540 14550 14580 18570

``record`` owns PX4's GCS port (SIH's GCS link streams LOCAL_POSITION_NED at ~50 Hz to
127.0.0.1:14550 from 18570, with no GCS needed to start it). Only one process can bind that
port, and ``kfrl-sitl --camera-only`` needs the same stream to render, so ``record`` forwards
every datagram unchanged to the renderer's ``--listen`` port and keeps, per LOCAL_POSITION_NED,
its arrival time on this host's ``time.monotonic()``: the clock the renderer's gates and the
daemon's camera stamps use. It ignores everything but sysid 1 / compid 1.

``analyse`` rebuilds the renderer's gates exactly (``sitl.world.sample_gates`` with the
renderer's seed, swing time zero at the renderer's ``t0_monotonic_s`` from its ready file) and
replays the trajectory through ``sitl.ground_truth.GroundTruth``, the mock's own recorder: a
gate pass is the crossing of the gate's plane along its normal (any pose, ``--course`` as
``kfrl-sitl`` takes it: a bundled name or a path), interpolated between two samples, compared
with the gate's true centre at that instant. The course frame is PX4's local NED: SIH boots at
the origin on the ground, as the course assumes.

``course`` picks what ``make demo COURSE=...`` picks (``onboard.demo.demo_course`` and
``demo_model``: a course needing v2 geometry flies ``policy_v2.onnx``) and checks the pair with
the daemon's own ``--check`` rules (``onboard.daemon.check``: a v1 model on a v2 course is
refused there), so a bad value fails before PX4 starts: exit 2 with the reason.

``yaw`` compares, per control tick of the daemon's ``flight.jsonl``, the yaw PX4 reported
(``yaw``, MAVSDK telemetry of PX4's attitude) with the yaw setpoint the daemon sent
(``yaw_sp``): the error, and the error against the setpoint of a few ticks before (PX4's lag).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:  # run as a script from anywhere: import this checkout's packages
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from sitl.ground_truth import GroundTruth  # noqa: E402
from sitl.world import load_sitl_course, sample_gates  # noqa: E402

AUTOPILOT = (1, 1)  # PX4 SITL instance 0: sysid 1, autopilot compid 1
FLYING_BELOW_Z_M = -0.3  # NED z above the ground at which the world box starts to count
TRAJECTORY_FIELDS = ("t_s", "x_m", "y_m", "z_m", "vx_m_s", "vy_m_s", "vz_m_s", "time_boot_ms")


def _loopback(addr: str) -> tuple[str, int]:
    host, _, port = addr.rpartition(":")
    if not host.startswith("127."):
        raise SystemExit(f"refused: {addr} is not a loopback address")
    return host, int(port)


def record(port: int, forward: str, out: Path, stop: threading.Event) -> int:
    """Bind 127.0.0.1:port, forward each datagram, write LOCAL_POSITION_NED rows to ``out``."""
    from pymavlink.dialects.v20 import common as mavlink2

    fwd = _loopback(forward)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", port))
    rx.settimeout(0.2)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True  # a bad datagram is skipped, never fatal
    rows = 0
    with open(out, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(TRAJECTORY_FIELDS)
        while not stop.is_set():
            try:
                data, _ = rx.recvfrom(65536)
            except TimeoutError:
                continue
            t_s = time.monotonic()  # arrival: the renderer gets the same datagram now
            tx.sendto(data, fwd)
            for m in parser.parse_buffer(data) or []:
                if (m.get_type() == "LOCAL_POSITION_NED"
                        and (m.get_srcSystem(), m.get_srcComponent()) == AUTOPILOT):
                    w.writerow((f"{t_s:.6f}", m.x, m.y, m.z, m.vx, m.vy, m.vz, m.time_boot_ms))
                    rows += 1
            f.flush()
    rx.close()
    tx.close()
    print(f"recorded {rows} LOCAL_POSITION_NED samples to {out}", flush=True)
    return 0


def load_trajectory(path: Path) -> np.ndarray:
    """(n, 4) array of t_s, x_m, y_m, z_m."""
    with open(path, newline="") as f:
        rows = [(float(r["t_s"]), float(r["x_m"]), float(r["y_m"]), float(r["z_m"]))
                for r in csv.DictReader(f)]
    return np.array(rows, dtype=np.float64).reshape(-1, 4)


def analyse(trajectory: np.ndarray, t0_s: float, seed: int, course_path: Path | str | None = None,
            static_gates: bool = False, omega_rad_s: float | None = None) -> dict[str, Any]:
    """Gate passes of a trajectory among the gates ``kfrl-sitl --camera-only --seed`` rendered."""
    course = load_sitl_course(course_path)
    gates = sample_gates(course, np.random.default_rng(seed), 1, dynamic=not static_gates,
                         omega_rad_s=omega_rad_s)
    gt = GroundTruth(course, gates, t0_s)
    for t_s, *pos in trajectory:
        p = np.array(pos)
        gt.step(float(t_s), p, flying=bool(p[2] < FLYING_BELOW_Z_M))
    out = gt.summary({"seed": seed, "samples": len(trajectory),
                      "clock": "host time.monotonic() at LOCAL_POSITION_NED arrival"})
    out["gates_result"] = gate_results(out["gate_passes"], len(course.gates))
    out["world_box_excess_m"] = round(world_box_excess_m(trajectory, course), 3)
    return out


def world_box_excess_m(trajectory: np.ndarray, course: Any) -> float:
    """How far the vehicle got outside the course's world box while flying (0 = never left)."""
    pos = trajectory[:, 1:4]
    pos = pos[pos[:, 2] < FLYING_BELOW_Z_M]
    if len(pos) == 0:
        return 0.0
    lo, hi = np.asarray(course.world.min_m), np.asarray(course.world.max_m)
    outside = np.maximum(lo - pos, 0.0) + np.maximum(pos - hi, 0.0)
    return float(np.linalg.norm(outside, axis=1).max())


def gate_results(passes: list[dict[str, Any]], n_gates: int) -> list[dict[str, Any]]:
    """Per gate, the first forward crossing: pass (inside the opening) or miss, with the distance."""
    results = []
    for gi in range(n_gates):
        first = next((p for p in passes if p["gate_index"] == gi and p["direction"] > 0), None)
        if first is None:
            results.append({"gate": gi + 1, "result": "not reached", "miss_m": None})
            continue
        results.append({"gate": gi + 1, "result": "pass" if first["inside_opening"] else "miss",
                        "miss_m": round(first["miss_m"], 3), "reached": first["reached"],
                        "t_s": first["t_s"]})
    return results


def table(paths: list[Path]) -> str:
    flights = [json.loads(p.read_text()) for p in paths]
    n_gates = max(len(g["gates_result"]) for g in flights)
    head = "".join(f" gate {k} | miss {k} (m) |" for k in range(1, n_gates + 1))
    lines = [f"| flight | seed | daemon exit |{head} outside world box (m) |",
             "|---:|---:|---:|" + "---|---:|" * n_gates + "---:|"]
    misses: list[float] = []
    reached = crossings = 0
    all_passed = 0
    for i, g in enumerate(flights, 1):
        r = g["gates_result"]
        cells = []
        for gr in r:
            cells += [gr["result"], "-" if gr["miss_m"] is None else f"{gr['miss_m']:.3f}"]
            if gr["miss_m"] is not None:
                misses.append(gr["miss_m"])
                crossings += 1
                reached += bool(gr.get("reached"))
        cells += ["", ""] * (n_gates - len(r))
        all_passed += all(gr["result"] == "pass" for gr in r)
        lines.append(f"| {i} | {g['seed']} | {g.get('daemon_exit', '?')} | " + " | ".join(cells)
                     + f" | {g.get('world_box_excess_m', 0.0):.2f} |")
    lines.append("")
    which = "both gates" if n_gates == 2 else f"all {n_gates} gates"
    lines.append(f"{which} passed: {all_passed}/{len(paths)} flights")
    if misses:
        m = np.array(misses)
        lines.append(f"miss distance over {len(m)} crossings: p50 {np.median(m):.3f} m, "
                     f"max {m.max():.3f} m; within the reach radius: {reached}/{crossings}")
    yaws = [(i, g["yaw"]) for i, g in enumerate(flights, 1) if g.get("yaw")]
    if yaws:
        lines.append("yaw, PX4's vs the setpoint (offboard ticks): " + "; ".join(
            f"flight {i}: |err| p50 {y['err_deg_p50']:.1f} max {y['err_deg_max']:.1f} deg, "
            f"lag {y['lag_s']:.2f} s" for i, y in yaws))
    return "\n".join(lines)


def resolve_course(spec: str, model: Path | None) -> tuple[Path | None, Path]:
    """``--course`` and ``--model`` as the demo resolves them: (course file, None for the
    default thesis course; the model). ValueError with the reason on a bad value."""
    from onboard.course import CourseError
    from onboard.demo import demo_course, demo_model

    try:
        course_file, v2 = demo_course(spec)
    except (CourseError, OSError) as e:
        raise ValueError(f"--course {spec!r}: {e}") from None
    if model is None:
        with contextlib.redirect_stdout(sys.stderr):  # its "flying the pursuit baseline" note
            model = demo_model(REPO / "onboard" / "data", v2, pursuit=False)
    elif not model.is_file():
        raise ValueError(f"--model {model}: no such file")
    return (None if course_file is None else course_file.resolve()), model.resolve()


def check_pair(course_file: Path | None, model: Path) -> None:
    """The daemon's own ``--check`` (config, course, model, the pair) on this run's config."""
    import tempfile

    from onboard.config import load_config
    from onboard.daemon import EXIT_OK, check

    with tempfile.TemporaryDirectory() as d:
        cfg_path = Path(d) / "flight.toml"
        write_config(cfg_path, 5600, Path(d) / "log", course_file, model)
        code, msg = check(load_config(cfg_path))
    if code != EXIT_OK:
        raise ValueError(msg)


def yaw_tracking(log_dir: Path, max_lag_ticks: int = 20) -> dict[str, Any] | None:
    """PX4's yaw vs the daemon's yaw setpoint over the offboard ticks that sent a command:
    |error| p50/max now, and the lag (in ticks of the log) that makes the error smallest."""
    path = log_dir / "flight.jsonl"
    if not path.exists():
        return None
    t, yaw, sp = [], [], []
    for line in path.read_text().splitlines():
        try:
            r = json.loads(line)
        except json.JSONDecodeError:
            continue  # a partial last line
        if r.get("kind") == "tick" and r.get("sent") and r.get("mode") == "OFFBOARD":
            t.append(float(r["t"]))
            yaw.append(float(r["yaw"]))
            sp.append(math.radians(float(r["yaw_sp"])))
    if len(t) < max_lag_ticks + 2:
        return None
    y, s = np.array(yaw), np.array(sp)

    def err(lag: int) -> np.ndarray:  # vehicle yaw at tick k vs the setpoint of tick k - lag
        e = y[lag:] - s[:len(s) - lag]
        return np.abs(np.degrees(np.arctan2(np.sin(e), np.cos(e))))

    best = min(range(max_lag_ticks + 1), key=lambda k: float(np.mean(err(k))))
    dt_s = float(np.median(np.diff(t)))
    e0, eb = err(0), err(best)
    rate = np.degrees(np.abs(np.diff(np.unwrap(s)))) / dt_s
    return {"ticks": len(t), "err_deg_p50": round(float(np.median(e0)), 2),
            "err_deg_max": round(float(e0.max()), 2), "lag_s": round(best * dt_s, 3),
            "err_deg_p50_at_lag": round(float(np.median(eb)), 2),
            "err_deg_max_at_lag": round(float(eb.max()), 2),
            "sp_rate_deg_s_max": round(float(rate.max()), 1),
            "sp_range_deg": [round(float(np.degrees(s.min())), 1),
                             round(float(np.degrees(s.max())), 1)]}


def write_config(out: Path, camera_port: int, log_dir: Path, course_file: Path | None = None,
                 model: Path | None = None) -> None:
    """The bundled flight.toml with this run's camera port and log dir (loopback, udpin 14540),
    course file ("" = the bundled default) and model (default: the bundled v1 policy)."""
    src = (REPO / "onboard" / "data" / "flight.toml").read_text()
    lines = []
    section = ""
    for line in src.splitlines():
        s = line.strip()
        if s.startswith("["):
            section = s
        if section == "[camera]" and s.startswith("port ="):
            line = f"port = {camera_port}"
        elif section == "[log]" and s.startswith("dir ="):
            line = f"dir = {json.dumps(str(log_dir))}"
        elif section == "[course]" and s.startswith("file =") and course_file is not None:
            line = f"file = {json.dumps(str(course_file))}"
        elif section == "[model]" and s.startswith(("path =", "params_file =")):
            # "" means the bundled file relative to the package; this copy lives elsewhere.
            key = s.split("=")[0].strip()
            target = (str(model or REPO / "onboard/data/policy.onnx") if key == "path"
                      else str(REPO / "firmware_params/kfrl.params"))
            line = f"{key} = {json.dumps(target)}"
        lines.append(line)
    out.write_text("\n".join(lines) + "\n")


def ports_free(ports: list[int]) -> int:
    busy = []
    for port in ports:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                busy.append(port)
    if busy:
        print(f"UDP ports in use on 127.0.0.1: {busy} (another PX4 SITL or GCS running?)",
              file=sys.stderr)
        return 1
    return 0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record")
    r.add_argument("--port", type=int, default=14550)
    r.add_argument("--forward", required=True, help="127.0.0.1:PORT of the renderer's --listen")
    r.add_argument("--out", type=Path, required=True)
    a = sub.add_parser("analyse")
    a.add_argument("--trajectory", type=Path, required=True)
    a.add_argument("--camera-ready", type=Path, required=True)
    a.add_argument("--seed", type=int, required=True)
    a.add_argument("--course", default=None, help="a bundled name or a TOML path (default: thesis v1)")
    a.add_argument("--daemon-exit", type=int, default=None)
    a.add_argument("--flight-log", type=Path, default=None,
                   help="the daemon's log dir: adds PX4's yaw vs the yaw setpoint")
    a.add_argument("--out", type=Path, required=True)
    t = sub.add_parser("table")
    t.add_argument("files", type=Path, nargs="+")
    k = sub.add_parser("course")
    k.add_argument("--course", default="thesis",
                   help="a bundled name (thesis, slalom, loop) or a course file")
    k.add_argument("--model", type=Path, default=None,
                   help="default: policy_v2.onnx for a course needing v2, else policy.onnx")
    c = sub.add_parser("config")
    c.add_argument("--out", type=Path, required=True)
    c.add_argument("--camera-port", type=int, required=True)
    c.add_argument("--log-dir", type=Path, required=True)
    c.add_argument("--course-file", type=Path, default=None, help="default: the bundled course")
    c.add_argument("--model", type=Path, default=None, help="default: the bundled v1 policy")
    y = sub.add_parser("yaw")
    y.add_argument("--log-dir", type=Path, required=True)
    f = sub.add_parser("ports-free")
    f.add_argument("ports", type=int, nargs="+")
    return p


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    if a.cmd == "record":
        stop = threading.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        return record(a.port, a.forward, a.out, stop)
    if a.cmd == "analyse":
        t0_s = float(json.loads(a.camera_ready.read_text())["t0_monotonic_s"])
        out = analyse(load_trajectory(a.trajectory), t0_s, a.seed, a.course)
        out["daemon_exit"] = a.daemon_exit
        if a.flight_log is not None:
            out["yaw"] = yaw_tracking(a.flight_log)
        tmp = a.out.with_suffix(".tmp")
        tmp.write_text(json.dumps(out, indent=2, default=str))
        os.replace(tmp, a.out)
        print(" ".join(f"gate {g['gate']}: {g['result']} "
                       f"{'' if g['miss_m'] is None else g['miss_m']}" for g in out["gates_result"]))
        return 0
    if a.cmd == "table":
        print(table(a.files))
        return 0
    if a.cmd == "course":
        try:
            course_file, model = resolve_course(a.course, a.model)
            check_pair(course_file, model)
        except ValueError as e:
            print(f"px4_sitl.sh: {e}", file=sys.stderr)
            return 2
        print(course_file or "")  # two lines: the course file ("" = the default), the model
        print(model)
        return 0
    if a.cmd == "config":
        write_config(a.out, a.camera_port, a.log_dir, a.course_file, a.model)
        return 0
    if a.cmd == "yaw":
        print(json.dumps(yaw_tracking(a.log_dir), indent=2))
        return 0
    return ports_free(a.ports)


if __name__ == "__main__":
    sys.exit(main())

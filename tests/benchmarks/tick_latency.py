"""Per-stage latency of the onboard control tick, old pipeline against new in one run, and
setpoint interval jitter at the mock.

Part 1 (no MAVSDK): the daemon's per-tick work on a scripted approach to the two gates, ticking on
absolute deadlines with asyncio at 20 Hz, idle and with the other core burnt by a busy-loop
subprocess, on the detections path (measurement in) and the image path (640x480 JPEG -> decode
-> ArUco + solvePnP -> camera -> NED -> pipeline). Frames are pre-rendered so rendering is not
measured. Stages (us): ``decode``, ``detect``, ``to_world``, ``tracker``, ``policy`` (observation
+ ONNX + action_to_velocity), ``safety``, and ``det->sp`` (from the measurement entering the
pipeline, or the JPEG for the image path, to the safe setpoint; MAVSDK's send is measured in
part 2). ``late`` is the tick's wake-up lateness (ms).

Sides. Each side is a worker subprocess running this file's tick code against one source tree:
``new`` is this tree; ``--baseline-rev REV`` adds ``old``, that git revision ``git archive``-d into
a temporary directory (the tick code here only uses interfaces both have: ``Pipeline``,
``tracker_for_policy``, ``OnnxPolicy``, the detector). Blocks of ticks alternate between the
sides, one side at a time and neither always first, so both see the same machine load.

Variants (``--variants``): ``plain`` ticks on the deadline; ``warm`` calls ``Pipeline.warm`` 1.5 ms
before the deadline and spins to it; ``warm+cv1`` is the daemon's way: that, with OpenCV on one
thread.

Models (``--model``): ``pursuit`` (default; a pursuit law exported to ONNX, CV tracker),
``bundled`` (``onboard/data/policy.onnx``, the trained policy, flown with the tracker of its
metadata: the pendulum EKF), or a path to an exported model.

Part 2 (real MAVSDK, the mock as a subprocess, detections path, this tree only): one flight; at
the mock, the arrival interval of each new setpoint value (ms) and MAVSDK's ``set_velocity_ned``
call (us). MAVSDK's own 20 Hz re-send is filtered out by only counting the first arrival of each
value.

Targets (issue 13): detections -> setpoint at 20 Hz at most 150 us (p50) above the old
plain-float pipeline (2b6ab16) and p99 <= 1.5 ms; with 640x480 ArUco p50 <= 3 ms, p99 <= 8 ms.

    .venv/bin/python tests/benchmarks/tick_latency.py --baseline-rev 2b6ab16 --no-mock \
        [--seconds 6] [--variants plain,warm+cv1] [--loads idle,loaded] [--model pursuit|bundled|PATH]
"""

from __future__ import annotations

import argparse
import asyncio
import inspect
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
BUNDLED_MODEL = ROOT / "onboard" / "data" / "policy.onnx"
STAGES = ("decode", "detect", "to_world", "tracker", "policy", "safety", "det->sp", "late")
RATE_HZ = 20.0
WARM_LEAD_MS = 1.5  # the daemon's warm-up lead: warm, then spin to the deadline


def _pct(v: list[float]) -> str:
    if not v:
        return "      -/-     "
    a = np.asarray(v)
    return f"{np.percentile(a, 50):7.1f}/{np.percentile(a, 99):<7.1f}"


# -- the worker: one source tree's tick --------------------------------------------------------

def _scene(n_frames: int):
    """A straight approach at 2.5 m/s towards the gates, with the gates swinging."""
    from onboard.course import load_course
    from sitl.world import sample_gates

    course = load_course(None)
    gates = sample_gates(course, np.random.default_rng(0), 1)
    t = np.arange(n_frames) / RATE_HZ
    pos = np.stack([np.minimum(-1.0 + 2.5 * (t % 6.0), 14.0), 0.3 * np.sin(t),
                    np.full_like(t, -2.5)], 1)
    return course, gates, t, pos


class _Side:
    """One variant's pipeline and scene position in a worker, kept across its blocks."""

    def __init__(self, model: Path, warm: bool, n: int) -> None:
        from onboard.detection import GateDetector
        from onboard.params import load_params, velocity_limits
        from onboard.pipeline import Pipeline, tracker_for_policy
        from onboard.policy import OnnxPolicy
        from onboard.safety import Safety, SafetyConfig

        self.course, self.gates, self.t, self.pos = _scene(n)
        policy = OnnxPolicy(model)
        scfg = SafetyConfig.from_box(self.course.world, velocity_limits(load_params(None)), 3.0)
        choice = tracker_for_policy(policy, policy.scenario, self.course)
        self.pipe = Pipeline(self.course, policy.scenario, policy, Safety(scfg), choice.cfg, 3.0,
                             1.0, tracker_kind=choice.kind, ekf_cfg=choice.ekf_cfg)
        self.warm = warm
        # Trees since the deferred tracker work tick as the daemon does (defer, send, settle).
        self.defer = "defer" in inspect.signature(Pipeline.tick).parameters
        self.det = GateDetector(self.course)
        self.rng = np.random.default_rng(1)
        self.k = 0

    def tick(self, jpegs: list[bytes] | None, stats: dict[str, list[float]]) -> None:
        from onboard.detection import camera_to_world
        from onboard.pipeline import Measurement
        from onboard.wire import decode_jpeg

        k, pos = self.k, self.pos
        self.k = (self.k + 1) % len(self.t)
        t0 = time.perf_counter_ns()
        if jpegs is not None:
            img = decode_jpeg(jpegs[k % len(jpegs)])
            t1 = time.perf_counter_ns()
            found = [(d.gate_index, d.centre_cam_m) for d in self.det.detect(img)]
            t2 = time.perf_counter_ns()
            stats["decode"].append((t1 - t0) / 1e3)
            stats["detect"].append((t2 - t1) / 1e3)
        else:
            centres = self.gates.centres_m(self.t[k])[0]
            found = [(gi, np.array([c[1] - pos[k, 1], c[2] - pos[k, 2], c[0] - pos[k, 0]])
                      + 0.02 * self.rng.standard_normal(3)) for gi, c in enumerate(centres)
                     if c[0] > pos[k, 0]]
        t3 = time.perf_counter_ns()
        meas = []
        if found:  # as the daemon does it: one conversion and one capture time per frame
            capture_s = time.monotonic() - 0.03
            world = camera_to_world([c for _, c in found], self.course.camera, pos[k], 0.0)
            meas = [Measurement(gi, capture_s, z, r)
                    for (gi, _), (z, r) in zip(found, world, strict=True)]
        t4 = time.perf_counter_ns()
        if self.defer:  # the daemon's way: the other gates' trackers after the setpoint
            out = self.pipe.tick(time.monotonic(), pos[k], np.array([2.5, 0.0, 0.0]), meas,
                                 defer=True)
            t5 = time.perf_counter_ns()
            self.pipe.settle()
        else:
            out = self.pipe.tick(time.monotonic(), pos[k], np.array([2.5, 0.0, 0.0]), meas)
            t5 = time.perf_counter_ns()
        stats["to_world"].append((t4 - t3) / 1e3)
        for key in ("tracker", "policy", "safety"):
            if key in out.latency_us:
                stats[key].append(out.latency_us[key])
        stats["det->sp"].append(((t5 - t0) if jpegs is not None else (t5 - t3)) / 1e3)


async def _block(side: _Side, n_ticks: int, jpegs: list[bytes] | None
                 ) -> dict[str, list[float]]:
    stats: dict[str, list[float]] = {k: [] for k in STAGES}
    period = 1.0 / RATE_HZ
    loop_t0 = time.monotonic()
    for j in range(n_ticks):
        deadline = loop_t0 + (j + 1) * period
        lead = WARM_LEAD_MS / 1e3 if side.warm else 0.0
        await asyncio.sleep(max(0.0, deadline - lead - time.monotonic()))
        if side.warm:
            side.pipe.warm(deadline)
            while time.monotonic() < deadline:
                pass
        stats["late"].append((time.monotonic() - deadline) * 1e3)
        side.tick(jpegs, stats)
    return stats


def _prerender(n: int) -> list[bytes]:
    from sitl.camera import GateCamera

    course, gates, t, pos = _scene(n)
    cam = GateCamera(course)
    return [cam.render_jpeg(pos[k], 0.0, gates.centres_m(t[k])[0], gates.angle_rad(t[k])[0])
            for k in range(n)]


def worker() -> int:
    """Serve blocks: one JSON request per stdin line ({"model", "variant", "image", "ticks"}),
    one JSON line of per-stage samples back."""
    sys.path.insert(0, str(Path.cwd()))
    jpegs = _prerender(120)
    import cv2

    default_threads = cv2.getNumThreads()
    sides: dict[tuple[str, str, bool], _Side] = {}
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        key = (req["model"], req["variant"], req["image"])
        if key not in sides:
            sides[key] = _Side(Path(req["model"]), req["variant"].startswith("warm"), 240)
        cv2.setNumThreads(1 if req["variant"].endswith("+cv1") else default_threads)
        stats = asyncio.run(_block(sides[key], req["ticks"], jpegs if req["image"] else None))
        print(json.dumps(stats), flush=True)
    return 0


# -- the parent: sides, interleaving, the table --------------------------------------------------

class _Worker:
    def __init__(self, name: str, tree: Path) -> None:
        self.name = name
        script = Path(__file__).resolve()
        if tree != ROOT:  # this file's tick code, run against the other tree
            script = tree / "tests" / "benchmarks" / "_tick_latency_worker.py"
            shutil.copyfile(__file__, script)
        self.proc = subprocess.Popen([sys.executable, str(script), "--worker"], cwd=tree,
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        self._read()

    def _read(self) -> dict:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            raise SystemExit(f"{self.name}: the worker died (exit {self.proc.wait()})")
        return json.loads(line)

    def block(self, req: dict) -> dict[str, list[float]]:
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        return self._read()

    def close(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()
        self.proc.wait(timeout=30)


def _baseline_tree(rev: str, tmp: Path) -> Path:
    tree = tmp / f"baseline-{rev}"
    tree.mkdir()
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
    return tree


def _interleaved(workers: list[_Worker], req: dict, blocks: int, n_ticks: int
                 ) -> dict[str, dict[str, list[float]]]:
    out = {w.name: {k: [] for k in STAGES} for w in workers}
    for b in range(blocks):
        for w in workers if b % 2 == 0 else workers[::-1]:
            for key, v in w.block({**req, "ticks": n_ticks // blocks}).items():
                out[w.name][key] += v
    return out


def part1(workers: list[_Worker], seconds: float, model: Path, variants: list[str],
          loads: list[str]) -> None:
    print("\nPart 1: per-stage latency, us (p50/p99); late in ms; sides interleaved; "
          "d50 = det->sp p50 minus the first side's")
    print(f"{'load':>6} {'path':>10} {'variant':>7} {'side':>4} "
          + " ".join(f"{c:>15}" for c in STAGES) + f" {'d50':>7}")
    for load in loads:
        burner = None
        if load == "loaded":
            burner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            for image in (False, True):
                for variant in variants:
                    req = {"model": str(model), "variant": variant, "image": image}
                    res = _interleaved(workers, req, 6, int(RATE_HZ * seconds))
                    base = np.percentile(res[workers[0].name]["det->sp"], 50)
                    for w in workers:
                        st = res[w.name]
                        d50 = np.percentile(st["det->sp"], 50) - base
                        print(f"{load:>6} {'image' if image else 'detections':>10} {variant:>7} "
                              f"{w.name:>4} " + " ".join(f"{_pct(st[c]):>15}" for c in STAGES)
                              + f" {d50:7.1f}", flush=True)
        finally:
            if burner is not None:
                burner.terminate()
                burner.wait(timeout=5)

def part2(model: Path, out: Path) -> None:
    from onboard import daemon
    from onboard.demo import Mock, flight_config
    from sitl.control import MockControl

    print("\nPart 2: one flight through the mock (detections path), real MAVSDK")
    for load in ("idle", "loaded"):
        burner = None
        if load == "loaded":
            burner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        mock = Mock(out / load, seed=7, camera="detections")
        try:
            ready = mock.wait_ready()
            cfg = flight_config(ready["api_port"], mock.camera_port, model, out / load,
                                "udp-detections", after_last_gate="hold")
            code, d = daemon.run(cfg, log_dir=out / load / "log")
            with MockControl(mock.control_port) as ctl:
                sps = ctl.setpoints()
        finally:
            mock.stop()
            if burner is not None:
                burner.terminate()
                burner.wait(timeout=5)
        # Arrival of each new value: as the mock read it (t_s) and as it reached the mock's
        # socket (t_kernel_s, the kernel's stamp: without the mock's own scheduling delay).
        firsts, firsts_kernel = [], []
        last = None
        for sp in sps:
            v = (sp["vx_m_s"], sp["vy_m_s"], sp["vz_m_s"])
            if v != last:
                firsts.append(sp["t_s"])
                firsts_kernel.append(sp.get("t_kernel_s", sp["t_s"]))
                last = v
        iv = np.diff(firsts) * 1e3
        keep = iv < 500  # the gaps before offboard and after the flight are not ticks
        iv, ivk = iv[keep], (np.diff(firsts_kernel) * 1e3)[keep]
        c = d.counters
        print(f"  {load:>6}: exit {code}, setpoint interval ms p50/p99/max "
              f"{np.percentile(iv, 50):.2f}/{np.percentile(iv, 99):.2f}/{iv.max():.2f} "
              f"(kernel stamps {np.percentile(ivk, 50):.2f}/{np.percentile(ivk, 99):.2f}/"
              f"{ivk.max():.2f}) "
              f"(n={len(iv)}), set_velocity_ned us p50/p99 {_pct(c.send_us)}, whole tick us "
              f"{_pct(c.tick_us)}, deadline misses {c.deadline_misses}", flush=True)



def main() -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--seconds", type=float, default=6.0, help="per configuration and side")
    p.add_argument("--baseline-rev", help="git revision of the old pipeline, e.g. 2b6ab16")
    p.add_argument("--no-mock", action="store_true")
    p.add_argument("--variants", default="plain,warm+cv1", help="plain, warm, warm+cv1")
    p.add_argument("--loads", default="idle,loaded")
    p.add_argument("--model", default="pursuit",
                   help="pursuit (built here, CV), bundled (onboard/data/policy.onnx), or a path")
    a = p.parse_args()
    if a.worker:
        return worker()
    sys.path.insert(0, str(ROOT))
    from onboard.policy import OnnxPolicy
    from tests.onboard.pursuit_model import build_pursuit_onnx

    tmp = Path(tempfile.mkdtemp(prefix="kfrl-ticklat-"))
    if a.model == "pursuit":
        model = build_pursuit_onnx(tmp / "pursuit.onnx")
    else:
        model = BUNDLED_MODEL if a.model == "bundled" else Path(a.model).resolve()
    print(f"model {model} (tracker {OnnxPolicy(model).tracker_kind or 'cv'}); baseline "
          f"{a.baseline_rev or '-'}; load average {open('/proc/loadavg').read().split()[:3]}")
    workers = []
    try:
        if a.baseline_rev:
            workers.append(_Worker("old", _baseline_tree(a.baseline_rev, tmp)))
        workers.append(_Worker("new", ROOT))
        part1(workers, a.seconds, model, a.variants.split(","), a.loads.split(","))
    finally:
        for w in workers:
            w.close()
    if not a.no_mock:
        part2(model, tmp)
    return 0


if __name__ == "__main__":
    sys.exit(main())

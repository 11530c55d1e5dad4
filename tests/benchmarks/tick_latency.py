"""Per-stage latency of the onboard control tick, and setpoint interval jitter at the mock.

Part 1 (in process, no MAVSDK): the daemon's per-tick work on a scripted approach to the two
gates, ticking on absolute deadlines with asyncio at 20 Hz and 50 Hz (and "hot": back to back, the
warm-cache lower bound), idle and with the other core burnt by a busy-loop subprocess, on the
detections path (measurement in) and the image path (640x480 JPEG -> decode -> ArUco + solvePnP
-> camera -> NED -> pipeline). Frames are pre-rendered so rendering is not measured. Stages (us):
``decode``, ``detect``, ``to_world``, ``tracker``, ``policy`` (observation + ONNX +
action_to_velocity), ``safety``, and ``det->sp`` (from the measurement entering the pipeline, or
the JPEG for the image path, to the safe setpoint; MAVSDK's send is measured in part 2). ``late``
is the tick's wake-up lateness (ms).

Variants (``--variants``, see ``VARIANTS``) run interleaved in blocks within each configuration,
so the shared machine's drift hits them alike; ``ratio`` is det->sp p50/p99 over the first
variant's. ``numpy`` is the pipeline before the plain-float rewrite (the frozen reference in
tests/onboard/_pipeline_reference.py) with the numpy frame helpers, as the daemon converts
today; ``float`` the current pipeline; ``+world``/``fw`` uses ``detection.camera_to_world``;
``+warm`` calls ``Pipeline.warm`` 1.5 ms before the deadline and spins to it; ``+cv1`` runs
OpenCV on one thread; ``+gc`` freezes and disables the GC during the block; ``+spin`` only
spins the last ms; ``+warmsleep`` warms 2 ms ahead, then sleeps (no spin) to the deadline.
``ekf-numpy`` is the current pipeline with each ``ScalarPendulumEKF`` swapped for the numpy
``PendulumEKF`` behind the wrapper the pipeline used before (``_NumpyEKFGate`` below); it needs
a pendulum-EKF model (``--model bundled``).

Models (``--model``): ``pursuit`` (default; a pursuit law exported to ONNX, CV tracker),
``bundled`` (``onboard/data/policy.onnx``, the trained policy, flown with the tracker of its
metadata: the pendulum EKF), or a path to an exported model.

Part 2 (real MAVSDK, the mock as a subprocess, detections path): one flight; at the mock, the
arrival interval of each new setpoint value (ms) and MAVSDK's ``set_velocity_ned`` call (us).
MAVSDK's own 20 Hz re-send is filtered out by only counting the first arrival of each value.

Targets (issue 6): detections -> setpoint p50 <= 150 us, p99 <= 500 us; with 640x480 ArUco
p50 <= 3 ms, p99 <= 8 ms.

    .venv/bin/python tests/benchmarks/tick_latency.py [--seconds 6] [--no-mock]
        [--variants numpy,float,fw+warm,fw+warm+cv1] [--loads idle,loaded]
        [--model pursuit|bundled|PATH]
    # the pendulum EKF before/after:
    .venv/bin/python tests/benchmarks/tick_latency.py --model bundled --no-mock \
        --variants ekf-numpy,float,fw+warm
"""

from __future__ import annotations

import argparse
import asyncio
import copy
import gc
import math
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from onboard import contract
from onboard.course import load_course
from onboard.demo import Mock, flight_config
from onboard.detection import GateDetector, body_to_ned, camera_to_body, camera_to_world
from onboard.estimator import PendulumEKF, code_of
from onboard.params import load_params, velocity_limits
from onboard.pipeline import Measurement, Pipeline, tracker_for_policy
from onboard.policy import OnnxPolicy
from onboard.safety import Safety, SafetyConfig
from onboard.wire import decode_jpeg
from sitl.camera import GateCamera
from sitl.world import sample_gates
from tests.onboard._pipeline_reference import ReferencePipeline
from tests.onboard.pursuit_model import build_pursuit_onnx


def _pct(v: list[float]) -> str:
    if not v:
        return "      -/-     "
    a = np.asarray(v)
    return f"{np.percentile(a, 50):7.1f}/{np.percentile(a, 99):<7.1f}"


def _scene(n_frames: int, rate_hz: float):
    """A straight approach at 2.5 m/s towards the gates, with the gates swinging."""
    course = load_course(None)
    gates = sample_gates(course, np.random.default_rng(0), 1)
    t = np.arange(n_frames) / rate_hz
    pos = np.stack([np.minimum(-1.0 + 2.5 * (t % 6.0), 14.0), 0.3 * np.sin(t),
                    np.full_like(t, -2.5)], 1)
    return course, gates, t, pos


def _prerender(course, gates, t, pos, n: int) -> list[bytes]:
    cam = GateCamera(course)
    out = []
    for k in range(n):
        centres = gates.centres_m(t[k])[0]
        angles = gates.angle_rad(t[k])[0]
        out.append(cam.render_jpeg(pos[k], 0.0, centres, angles))
    return out


@dataclass(frozen=True)
class Variant:
    """One way of running the tick; variants run interleaved in blocks, so a shared machine's
    drift hits them alike and their ratios mean something."""

    name: str
    reference: bool = False  # the numpy pipeline the plain-float one replaced
    gc_off: bool = False  # gc.freeze() + gc.disable() around the block (collect after it)
    spin_ms: float = 0.0  # sleep until deadline - spin_ms, then busy-wait to the deadline
    warm: bool = False  # with spin_ms: Pipeline.warm() first, then spin
    sleep_after_warm: bool = False  # sleep (not spin) from the warm-up to the deadline
    cv_threads: int | None = None  # cv2.setNumThreads for the block (None: OpenCV's default)
    fast_world: bool = False  # detection.camera_to_world instead of the numpy frame helpers
    numpy_ekf: bool = False  # the numpy PendulumEKF behind the old wrapper (pendulum models)


VARIANTS = {v.name: v for v in (
    Variant("numpy", reference=True),  # before: the numpy pipeline, numpy frame helpers
    Variant("float"),
    Variant("float+gc", gc_off=True),
    Variant("float+spin", spin_ms=1.0),
    Variant("float+warm", spin_ms=1.5, warm=True),
    Variant("float+world", fast_world=True),
    Variant("fw+warm", fast_world=True, spin_ms=1.5, warm=True),
    Variant("fw+warm+cv1", fast_world=True, spin_ms=1.5, warm=True, cv_threads=1),
    Variant("fw+cv1", fast_world=True, cv_threads=1),
    Variant("fw+warmsleep", fast_world=True, spin_ms=2.0, warm=True, sleep_after_warm=True),
    Variant("fw+warmsleep+cv1", fast_world=True, spin_ms=2.0, warm=True, sleep_after_warm=True,
            cv_threads=1),
    Variant("float+cv1", cv_threads=1),
    Variant("ekf-numpy", numpy_ekf=True),  # before ScalarPendulumEKF
    Variant("ekf-numpy+warm", numpy_ekf=True, fast_world=True, spin_ms=1.5, warm=True),
)}

BUNDLED_MODEL = Path(__file__).resolve().parents[2] / "onboard" / "data" / "policy.onnx"


class _NumpyEKFGate:
    """Frozen copy of the wrapper the pipeline used before ``ScalarPendulumEKF``: the numpy
    ``PendulumEKF`` behind the pipeline's per-gate interface (the "before" of the EKF tick)."""

    def __init__(self, ekf: PendulumEKF) -> None:
        self.ekf = ekf

    @property
    def initialized(self) -> bool:
        return self.ekf.initialized

    @property
    def time_since_update_s(self) -> float:
        return self.ekf.time_since_update_s

    @property
    def p(self) -> list[float]:
        return [float(c) for c in self.ekf.position_m]

    def predict(self, dt_s: float) -> None:
        self.ekf.predict(dt_s)

    def update(self, z: list[float], range_m: float) -> int:
        return code_of(self.ekf.update(np.array(z, dtype=np.float64), range_m).reason)

    def relative(self, pos: list[float], vel: list[float], v_max_m_s: float
                 ) -> tuple[list[float], list[float]]:
        rp, rv = self.ekf.relative_prediction(np.array(pos), np.array(vel), v_max_m_s)
        return [float(c) for c in rp], [float(c) for c in rv]

    def copy(self) -> _NumpyEKFGate:
        return _NumpyEKFGate(copy.deepcopy(self.ekf))


def _pipeline(course, model: Path, v: Variant):
    """The pipeline as the daemon builds it: the tracker the model was trained with."""
    policy = OnnxPolicy(model)
    scfg = SafetyConfig.from_box(course.world, velocity_limits(load_params(None)), 3.0)
    choice = tracker_for_policy(policy, policy.scenario, course)
    if v.reference:  # the frozen numpy pipeline knows only the CV tracker
        return ReferencePipeline(course, policy.scenario, policy, Safety(scfg), choice.cfg,
                                 3.0, 1.0)
    pipe = Pipeline(course, policy.scenario, policy, Safety(scfg), choice.cfg, 3.0, 1.0,
                    tracker_kind=choice.kind, ekf_cfg=choice.ekf_cfg)
    if v.numpy_ekf:
        if choice.kind != "pendulum_ekf":
            raise SystemExit(f"variant {v.name}: needs a pendulum-EKF model (--model bundled)")
        pipe.trackers = [_NumpyEKFGate(PendulumEKF(np.array(g.pivot_m), choice.cfg,
                                                   choice.ekf_cfg)) for g in course.gates]
    return pipe


STAGES = ("decode", "detect", "to_world", "tracker", "policy", "safety", "det->sp", "late")


class _State:
    """One variant's pipeline and scene position, kept across its blocks."""

    def __init__(self, v: Variant, rate_hz: float, n: int, model: Path) -> None:
        self.v = v
        self.course, self.gates, self.t, self.pos = _scene(n, rate_hz)
        self.pipe = _pipeline(self.course, model, v)
        self.det = GateDetector(self.course)
        self.rng = np.random.default_rng(1)
        self.k = 0
        self.stats: dict[str, list[float]] = {k: [] for k in STAGES}


async def _wait(deadline: float, st: _State) -> None:
    v = st.v
    wake = deadline - v.spin_ms / 1e3
    await asyncio.sleep(max(0.0, wake - time.monotonic()))
    if v.warm:
        st.pipe.warm(deadline)
    if v.sleep_after_warm:
        await asyncio.sleep(max(0.0, deadline - time.monotonic()))
    while v.spin_ms and time.monotonic() < deadline:
        pass


def _one_tick(st: _State, image: bool, jpegs: list[bytes] | None) -> None:
    k, pos, course, stats = st.k, st.pos, st.course, st.stats
    st.k = (st.k + 1) % len(st.t)
    t0 = time.perf_counter_ns()
    meas = []
    if image:
        assert jpegs is not None
        img = decode_jpeg(jpegs[k % len(jpegs)])
        t1 = time.perf_counter_ns()
        found = [(d.gate_index, d.centre_cam_m) for d in st.det.detect(img)]
        t2 = time.perf_counter_ns()
        stats["decode"].append((t1 - t0) / 1e3)
        stats["detect"].append((t2 - t1) / 1e3)
    else:
        centres = st.gates.centres_m(st.t[k])[0]
        found = [(gi, np.array([c[1] - pos[k, 1], c[2] - pos[k, 2], c[0] - pos[k, 0]])
                  + 0.02 * st.rng.standard_normal(3)) for gi, c in enumerate(centres)
                 if c[0] > pos[k, 0]]
    t3 = time.perf_counter_ns()
    if found and st.v.fast_world:
        capture_s = time.monotonic() - 0.03
        for (gi, _), (z, r) in zip(found, camera_to_world([c for _, c in found], course.camera,
                                                          pos[k], 0.0), strict=True):
            meas.append(Measurement(gi, capture_s, z, r))
    elif found:  # as the daemon does it: one conversion and one capture time per frame
        capture_s = time.monotonic() - 0.03
        rel = body_to_ned(camera_to_body(np.array([c for _, c in found]), course.camera), 0.0)
        zs = pos[k] + rel
        ranges = np.linalg.norm(rel, axis=1)
        for j, (gi, _) in enumerate(found):
            z = zs[j]
            meas.append(Measurement(gi, capture_s, (float(z[0]), float(z[1]), float(z[2])),
                                    float(ranges[j])))
    t4 = time.perf_counter_ns()
    out = st.pipe.tick(time.monotonic(), pos[k], np.array([2.5, 0.0, 0.0]), meas)
    t5 = time.perf_counter_ns()
    stats["to_world"].append((t4 - t3) / 1e3)
    for key in ("tracker", "policy", "safety"):
        if key in out.latency_us:
            stats[key].append(out.latency_us[key])
    stats["det->sp"].append(((t5 - t0) if image else (t5 - t3)) / 1e3)


async def _block(st: _State, rate_hz: float, n_ticks: int, image: bool,
                 jpegs: list[bytes] | None, hot: bool) -> None:
    v = st.v
    default_threads = cv2.getNumThreads()
    if v.cv_threads is not None:
        cv2.setNumThreads(v.cv_threads)
    if v.gc_off:
        gc.collect()
        gc.freeze()
        gc.disable()
    try:
        period = 1.0 / rate_hz
        loop_t0 = time.monotonic()
        for j in range(n_ticks):
            if not hot:
                deadline = loop_t0 + (j + 1) * period
                await _wait(deadline, st)
                st.stats["late"].append((time.monotonic() - deadline) * 1e3)
            _one_tick(st, image, jpegs)
    finally:
        if v.gc_off:
            gc.enable()
            gc.unfreeze()
            gc.collect()  # what the daemon would do between flights
        cv2.setNumThreads(default_threads)


async def _run(rate_hz: float, seconds: float, image: bool, model: Path,
               jpegs: list[bytes] | None, variants: list[Variant], hot: bool = False,
               blocks: int = 6) -> dict[str, dict[str, list[float]]]:
    """Every variant ``seconds`` of ticks at ``rate_hz``, interleaved in ``blocks`` blocks.
    ``hot``: back to back, no sleeping (warm caches: the lower bound)."""
    n = max(int(rate_hz * seconds), blocks)
    states = [_State(v, rate_hz, n, model) for v in variants]
    for b in range(blocks):
        order = states if b % 2 == 0 else states[::-1]  # neither variant always goes first
        for st in order:
            await _block(st, rate_hz, n // blocks, image, jpegs, hot)
    return {st.v.name: st.stats for st in states}


def part1(seconds: float, model: Path, variants: list[Variant], loads: list[str]) -> None:
    course, gates, t, pos = _scene(120, 20.0)
    jpegs = _prerender(course, gates, t, pos, 120)
    print("\nPart 1: per-stage latency, us (p50/p99); late in ms; variants interleaved; "
          "ratio = det->sp p50/p99 over the first variant's")
    print(f"{'rate':>5} {'load':>6} {'path':>10} {'variant':>11} "
          + " ".join(f"{c:>15}" for c in STAGES) + "   ratio p50/p99")
    for load in loads:
        burner = None
        if load == "loaded":
            burner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            for rate in (20.0, 50.0, 1e4):
                for image in (False, True):
                    hot = rate >= 1e4
                    res = asyncio.run(_run(rate, 0.05 if hot else seconds, image, model, jpegs,
                                           variants, hot=hot))
                    base = np.asarray(res[variants[0].name]["det->sp"])
                    for v in variants:
                        st = res[v.name]
                        d = np.asarray(st["det->sp"])
                        r50 = np.percentile(d, 50) / np.percentile(base, 50)
                        r99 = np.percentile(d, 99) / np.percentile(base, 99)
                        label = "hot" if hot else f"{rate:.0f}"
                        print(f"{label:>5} {load:>6} {'image' if image else 'detections':>10} "
                              f"{v.name:>11} " + " ".join(f"{_pct(st[c]):>15}" for c in STAGES)
                              + f"   {r50:.2f}/{r99:.2f}", flush=True)
        finally:
            if burner is not None:
                burner.terminate()
                burner.wait(timeout=5)


def part2(model: Path, out: Path) -> None:
    from onboard import daemon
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
    p.add_argument("--seconds", type=float, default=6.0, help="per configuration")
    p.add_argument("--no-mock", action="store_true")
    p.add_argument("--variants", default="numpy,float,fw+warm,fw+warm+cv1",
                   help=f"comma-separated, first = the ratios' base; from {sorted(VARIANTS)}")
    p.add_argument("--loads", default="idle,loaded")
    p.add_argument("--model", default="pursuit",
                   help="pursuit (built here, CV), bundled (onboard/data/policy.onnx), or a path")
    a = p.parse_args()
    variants = [VARIANTS[name] for name in a.variants.split(",")]
    tmp = Path(tempfile.mkdtemp(prefix="kfrl-ticklat-"))
    if a.model == "pursuit":
        model = build_pursuit_onnx(tmp / "pursuit.onnx")
    else:
        model = BUNDLED_MODEL if a.model == "bundled" else Path(a.model)
    kind = OnnxPolicy(model).tracker_kind or "cv"
    print(f"contract DT_S {contract.DT_S} s; model {model} (tracker {kind}); load average "
          f"{open('/proc/loadavg').read().split()[:3]}")
    part1(a.seconds, model, variants, a.loads.split(","))
    if not a.no_mock:
        part2(model, tmp)
    return 0 if math.isfinite(0.0) else 1


if __name__ == "__main__":
    sys.exit(main())

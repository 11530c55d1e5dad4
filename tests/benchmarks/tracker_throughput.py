"""Gate tracker benchmarks: throughput (filterpy vs batched numpy) and prediction accuracy.

    python -m tests.benchmarks.tracker_throughput            # throughput table (Markdown)
    python -m tests.benchmarks.tracker_throughput --rmse     # prediction RMSE on swinging gates

Throughput: microseconds per filter for one predict + update, medians over repeats, for the
filterpy ``CVTracker`` and ``PendulumEKF`` (N = 1, what flies), and ``BatchedTracker`` and
``BatchedPendulumEKF`` (what trains) at N = 1, 64, 1024, 16384.

RMSE: the drone flies straight at gate 1 of the default course at 3 m/s from 8 m; the gate
swings (``sitl.world.sample_gates``); every 0.05 s a detection with sigma = 0.03 + 0.01 range
arrives. At each step the tracker's centre predicted at t + tau (tau = distance / 3 m/s) is
compared with the true centre at t + tau, and so is the raw detection (what a policy fed the
detection directly would get). Fixed seed: the numbers are reproducible.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from filterpy.kalman import KalmanFilter

from onboard.contract import DT_S, V_MAX_M_S, time_to_reach_s
from onboard.course import load_course
from onboard.estimation import (
    FAST_CV,
    BatchedPendulumEKF,
    BatchedTracker,
    CVTracker,
    PendulumEKF,
    TrackerConfig,
    make_tracker,
)
from sitl.world import GateMotions, sample_gates

BATCH_SIZES = (1, 64, 1024, 16384)


def _time_per_call_s(fn, calls: int, repeats: int) -> float:
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        samples.append((time.perf_counter() - t0) / calls)
    return float(np.median(samples))


def throughput_us(repeats: int = 7, seed: int = 0) -> dict[str, float]:
    """us per filter per predict + update: ``filterpy`` and ``batched N=...``."""
    rng = np.random.default_rng(seed)
    out: dict[str, float] = {}
    z1 = np.array([8.0, 0.5, -4.0 + 1.5])
    for name, single in (("filterpy CVTracker (N=1)", CVTracker(TrackerConfig())),
                         ("filterpy PendulumEKF (N=1)", PendulumEKF([8.0, 0.0, -4.0]))):
        single.update(z1, 5.0)

        def step_single(single=single) -> None:
            single.predict(DT_S)
            single.update(z1 + 0.01 * rng.normal(size=3), 5.0)

        out[name] = _time_per_call_s(step_single, 300, repeats) * 1e6
    # The bare filterpy filter, without the track management and Mahalanobis gate, for reference.
    bare = KalmanFilter(dim_x=6, dim_z=3)
    bare.H = np.hstack([np.eye(3), np.zeros((3, 3))])
    bare.F[:3, 3:] = DT_S * np.eye(3)
    bare.R *= 0.01

    def step_bare() -> None:
        bare.predict()
        bare.update(z1 + 0.01 * rng.normal(size=3))

    out["filterpy KalmanFilter alone"] = _time_per_call_s(step_bare, 300, repeats) * 1e6
    for n in BATCH_SIZES:
        bt = BatchedTracker(n, TrackerConfig())
        z = rng.normal(size=(n, 3))
        r = np.full(n, 5.0)
        bt.update(z, r)
        zs = [z + 0.01 * rng.normal(size=(n, 3)) for _ in range(4)]
        k = [0]

        def step_batched(bt=bt, zs=zs, r=r, k=k) -> None:
            bt.predict(DT_S)
            bt.update(zs[k[0] & 3], r)
            k[0] += 1

        calls = max(5, 20000 // n)
        out[f"batched CV N={n}"] = _time_per_call_s(step_batched, calls, repeats) * 1e6 / n
        be = BatchedPendulumEKF(np.tile([8.0, 0.0, -4.0], (n, 1)))
        be.update(np.tile(z1, (n, 1)), r)

        def step_ekf(be=be, zs=zs, r=r, k=k) -> None:
            be.predict(DT_S)
            be.update(np.tile(z1, (zs[0].shape[0], 1)) + 0.01 * zs[k[0] & 3], r)
            k[0] += 1

        out[f"batched EKF N={n}"] = _time_per_call_s(step_ekf, calls, repeats) * 1e6 / n
    return out


def approach_errors(
    gates: GateMotions,
    tracker,
    episode: int,
    rng: np.random.Generator,
    start_range_m: float = 8.0,
    speed_m_s: float = V_MAX_M_S,
    dt_s: float = DT_S,
    lead_in_s: float = 0.0,
    fixed_tau_s: float | None = None,
    max_scored_s: float = 10.0,
) -> tuple[np.ndarray, np.ndarray]:
    """One approach of gate 0 in world ``episode``: per-step errors (m) of the tracker's
    prediction at t + tau and of the raw detection, both against the true centre at t + tau.
    ``lead_in_s`` of observation (hovering at the start range) come first, unscored;
    ``fixed_tau_s`` replaces tau = distance / speed."""
    g = gates.select(np.array([episode]))
    centre0 = g.centres_m(0.0)[0, 0]
    pivot_x = float(g.pivot_m[0, 0, 0])
    drone = np.array([pivot_x - start_range_m, 0.0, centre0[2]])
    track_err: list[float] = []
    raw_err: list[float] = []
    t = 0.0
    steps_lead = round(lead_in_s / dt_s)
    for k in range(10_000):
        if k > steps_lead:
            drone[0] += speed_m_s * dt_s
        if drone[0] >= pivot_x - 0.3 or t > lead_in_s + max_scored_s:
            break
        true_now = g.centres_m(t)[0, 0]
        rng_m = float(np.linalg.norm(true_now - drone))
        sigma = 0.03 + 0.01 * rng_m
        z = true_now + sigma * rng.normal(size=3)
        if k > 0:
            tracker.predict(dt_s)
        tracker.update(z, rng_m)
        if k >= steps_lead:
            est = tracker.position_m
            tau = (
                float(time_to_reach_s(np.linalg.norm(est - drone), speed_m_s))
                if fixed_tau_s is None
                else fixed_tau_s
            )
            true_later = g.centres_m(t + tau)[0, 0]
            pred, _ = tracker.predict_ahead(tau)
            track_err.append(float(np.linalg.norm(pred - true_later)))
            raw_err.append(float(np.linalg.norm(z - true_later)))
        t += dt_s
    return np.array(track_err), np.array(raw_err)


def rmse_swinging_gate(
    episodes: int = 200,
    seed: int = 2026,
    kind: str = "cv",
    cfg: TrackerConfig | None = None,
    **kw,
) -> tuple[float, float]:
    """(tracker RMSE, raw-detection RMSE) in metres over ``episodes`` approaches."""
    course = load_course()
    rng = np.random.default_rng(seed)
    gates = sample_gates(course, rng, n=episodes, dynamic=True)
    tr_all, raw_all = [], []
    for e in range(episodes):
        pivot = gates.pivot_m[e, 0]
        tracker = make_tracker(kind, cfg or TrackerConfig(), pivot_m=pivot)  # type: ignore[arg-type]
        tr, raw = approach_errors(gates, tracker, e, rng, **kw)
        tr_all.append(tr)
        raw_all.append(raw)
    tr_v = np.concatenate(tr_all)
    raw_v = np.concatenate(raw_all)
    return float(np.sqrt(np.mean(tr_v**2))), float(np.sqrt(np.mean(raw_v**2)))


def _print_throughput() -> None:
    res = throughput_us()
    base = res["filterpy CVTracker (N=1)"]
    print("| tracker | us per filter (predict + update) | speed-up vs filterpy CVTracker |")
    print("|---|---|---|")
    for name, us in res.items():
        print(f"| {name} | {us:.3f} | {base / us:.1f}x |")


def _print_rmse() -> None:
    print("| scenario | tracker RMSE (m) | raw detection RMSE (m) |")
    print("|---|---|---|")
    variants = (
        ("CV, TrackerConfig() defaults (q = 0.03)", "cv", None),
        ("CV, FAST_CV (q = 1.5)", "cv", FAST_CV),
        ("pendulum EKF", "pendulum_ekf", None),
    )
    for label, kind, cfg in variants:
        tr, raw = rmse_swinging_gate(kind=kind, cfg=cfg)
        print(f"| {label}: approach from 8 m at 3 m/s, tau = d / v | {tr:.3f} | {raw:.3f} |")
    for label, kind, cfg in variants:
        tr, raw = rmse_swinging_gate(
            episodes=50, kind=kind, cfg=cfg, lead_in_s=20.0, fixed_tau_s=2.0, speed_m_s=0.0
        )
        print(f"| {label}: hover at 8 m, 20 s lead-in, tau = 2 s | {tr:.3f} | {raw:.3f} |")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--rmse", action="store_true", help="print the prediction RMSE table")
    args = ap.parse_args(argv)
    if args.rmse:
        _print_rmse()
    else:
        _print_throughput()


__all__ = ["approach_errors", "rmse_swinging_gate", "throughput_us"]

if __name__ == "__main__":
    main()

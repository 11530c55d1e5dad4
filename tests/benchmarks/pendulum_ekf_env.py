"""Batched pendulum EKF benchmarks: filter throughput and what it does for a policy in the env.

    python -m tests.benchmarks.pendulum_ekf_env              # both tables (Markdown)
    python -m tests.benchmarks.pendulum_ekf_env --throughput # only the filter table

Throughput: microseconds per filter for one predict + update + relative_prediction on swinging
gates, medians over repeats, for ``BatchedTracker`` (CV) and ``BatchedPendulumEKF`` at several N.

Env: ``GatesVecEnv(250)`` on 3d-RSP_DG-continuous flown by the "fly at the observation" policy
(action = obs[:3], the predicted gate direction at full speed); success over the first episode of
every copy, and env steps per second, for ``tracker_kind`` "cv" (defaults) and "pendulum_ekf",
same seeds. With observation "truth" this policy succeeds every time, so its success measures
the prediction, not a learned controller.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from onboard.contract import V_MAX_M_S
from onboard.estimation import BatchedPendulumEKF, BatchedTracker, TrackerConfig
from training.envs.vec_env import GatesVecEnv


def _throughput_us(tracker: BatchedTracker | BatchedPendulumEKF, n: int, repeats: int) -> float:
    rng = np.random.default_rng(0)
    pivot = np.array([8.0, 0.0, -4.0])
    t = rng.uniform(0, 10, n)
    times = []
    drone = np.zeros((n, 3))
    for k in range(repeats):
        th = 0.4 * np.sin(0.7 * (t + 0.05 * k))
        z = np.tile(pivot, (n, 1))
        z[:, 1] += 1.6 * np.sin(th)
        z[:, 2] -= 1.6 * np.cos(th)
        z += 0.1 * rng.standard_normal((n, 3))
        t0 = time.perf_counter()
        tracker.predict(0.05)
        tracker.update(z, np.full(n, 8.0))
        tracker.relative_prediction(drone, drone, V_MAX_M_S)
        times.append(time.perf_counter() - t0)
    return float(np.median(times[10:])) * 1e6 / n


def throughput_table(sizes: tuple[int, ...] = (1, 32, 256, 1024, 4096)) -> str:
    rows = ["| N | CV us/filter | pendulum EKF us/filter |", "|---|---|---|"]
    cfg = TrackerConfig()
    for n in sizes:
        cv = _throughput_us(BatchedTracker(n, cfg), n, 200)
        ekf = _throughput_us(BatchedPendulumEKF(np.tile([8.0, 0.0, -4.0], (n, 1)), cfg), n, 200)
        rows.append(f"| {n} | {cv:.3f} | {ekf:.3f} |")
    return "\n".join(rows)


def fly_at_observation(tracker_kind: str, seed: int, n: int = 250) -> tuple[float, float]:
    """(success rate, env steps/s) of the fly-at-observation policy."""
    env = GatesVecEnv(n, observation="kf", tracker_kind=tracker_kind)
    env.seed(seed)
    obs = env.reset()
    done = np.zeros(n, dtype=bool)
    success = np.zeros(n, dtype=bool)
    steps = 0
    t0 = time.perf_counter()
    for _ in range(1000):
        obs, _, dones, infos = env.step(obs[:, :3].copy())
        steps += 1
        for i in np.flatnonzero(dones & ~done):
            done[i] = True
            success[i] = bool(infos[i].get("success"))
        if done.all():
            break
    return float(success.mean()), steps * n / (time.perf_counter() - t0)


def env_table(seeds: tuple[int, ...] = (12345, 777)) -> str:
    rows = ["| seed | tracker_kind | success | env steps/s |", "|---|---|---|---|"]
    for seed in seeds:
        for kind in ("cv", "pendulum_ekf"):
            s, sps = fly_at_observation(kind, seed)
            rows.append(f"| {seed} | {kind} | {s:.3f} | {sps:,.0f} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--throughput", action="store_true", help="only the filter throughput table")
    args = ap.parse_args(argv)
    print(throughput_table())
    if not args.throughput:
        print()
        print(env_table())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Env-steps/s of the single KFRL env and the vector env (N = 64, 1024), with the Kalman tracker
("kf") and without it ("truth"), random actions, median over a few repeats.

    .venv/bin/python tests/benchmarks/env_throughput.py [--repeats 5]

Prints a Markdown table; the ratio is against the single env with the same observation.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from training.envs import GatesEnv, GatesVecEnv

SCENARIO = dict(dims="3d", gates="dynamic", start="random")  # RSP_DG 3D, px4 dynamics


def single_steps_per_s(observation: str, steps: int) -> float:
    env = GatesEnv(observation=observation, **SCENARIO)
    env.reset(seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, 3)).astype(np.float32)
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - t0)


def vec_steps_per_s(observation: str, n: int, steps: int) -> float:
    vec = GatesVecEnv(n, observation=observation, **SCENARIO)
    vec.seed(0)
    vec.reset()
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, n, 3)).astype(np.float32)
    t0 = time.perf_counter()
    for a in actions:
        vec.step(a)
    return n * steps / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    rows = []
    for observation in ("kf", "truth"):
        single = statistics.median(
            single_steps_per_s(observation, 2000) for _ in range(args.repeats)
        )
        rows.append(("single", 1, observation, single, 1.0))
        for n, steps in ((64, 300), (1024, 60)):
            rate = statistics.median(
                vec_steps_per_s(observation, n, steps) for _ in range(args.repeats)
            )
            rows.append(("vec", n, observation, rate, rate / single))
    print("| env | N | observation | env-steps/s | vs single |")
    print("|---|---:|---|---:|---:|")
    for kind, n, observation, rate, ratio in rows:
        print(f"| {kind} | {n} | {observation} | {rate:,.0f} | {ratio:.1f}x |")


if __name__ == "__main__":
    main()

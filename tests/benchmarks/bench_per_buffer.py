"""Prioritized replay cost: sample + priority update per batch vs SB3's uniform ReplayBuffer.

Prints a table; no assertions. Run: ``.venv/bin/python tests/benchmarks/bench_per_buffer.py``.
"""

from __future__ import annotations

import time

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer

from training.algos import PrioritizedReplayBuffer

OBS_SPACE = spaces.Box(-1, 1, (3,), np.float32)
ACT_SPACE = spaces.Discrete(4)


def _fill(buffer: ReplayBuffer, n: int) -> None:
    obs = np.zeros((1, 3), np.float32)
    for _ in range(n):
        buffer.add(obs, obs, np.zeros(1), np.zeros(1), np.zeros(1), [{}])


def _time_per_batch_ms(buffer: ReplayBuffer, batch_size: int, repeats: int) -> float:
    start = time.perf_counter()
    for _ in range(repeats):
        samples = buffer.sample(batch_size)
        if isinstance(buffer, PrioritizedReplayBuffer):
            buffer.update_priorities(samples.leaf_indices, np.random.random(batch_size))
    return (time.perf_counter() - start) / repeats * 1e3


def main() -> None:
    th.set_num_threads(1)
    np.random.seed(0)
    header = ("buffer", "batch", "uniform ms", "PER ms", "add us uniform", "add us PER")
    widths = (8, 6, 11, 8, 15, 11)
    print(" ".join(f"{name:>{width}}" for name, width in zip(header, widths, strict=True)))
    for size in (10_000, 80_000):
        for batch in (512, 6000):
            uniform = ReplayBuffer(size, OBS_SPACE, ACT_SPACE, device="cpu")
            per = PrioritizedReplayBuffer(size, OBS_SPACE, ACT_SPACE, device="cpu")
            start = time.perf_counter()
            _fill(uniform, size)
            add_uniform_us = (time.perf_counter() - start) / size * 1e6
            start = time.perf_counter()
            _fill(per, size)
            add_us = (time.perf_counter() - start) / size * 1e6
            repeats = 50
            print(
                f"{size:>8} {batch:>6} {_time_per_batch_ms(uniform, batch, repeats):>11.2f} "
                f"{_time_per_batch_ms(per, batch, repeats):>8.2f} {add_uniform_us:>15.1f} {add_us:>11.1f}"
            )


def bench_thesis_updates(timed_steps: int = 500) -> None:
    """Wall time per env step of learn() with the thesis' 2D d3qn / per networks and batches."""
    import gymnasium as gym

    from training.algos.hparams import thesis_hparams
    from training.algos.registry import algo_class

    print(f"\n{'algo':>6} {'batch':>6} {'ms/step (incl. 1 update)':>25}")
    for algo in ("d3qn", "per"):
        n_steps = thesis_hparams(algo, "2d")["learning_starts"] + timed_steps
        kwargs = thesis_hparams(algo, "2d", total_timesteps=n_steps)
        env = gym.make("CartPole-v1")
        model = algo_class(algo)("MlpPolicy", env, seed=0, **kwargs)
        model.learn(kwargs["learning_starts"])  # fill the warm-up first, untimed
        start = time.perf_counter()
        model.learn(n_steps - kwargs["learning_starts"], reset_num_timesteps=False)
        per_step_ms = (time.perf_counter() - start) / (n_steps - kwargs["learning_starts"]) * 1e3
        print(f"{algo:>6} {kwargs['batch_size']:>6} {per_step_ms:>25.1f}")


if __name__ == "__main__":
    main()
    bench_thesis_updates()

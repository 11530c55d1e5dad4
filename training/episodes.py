"""``episodes.csv``: one row per finished training episode (thesis ch. 5.1.1), from an SB3 callback."""

from __future__ import annotations

import csv
import time
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

EPISODE_FIELDS = (
    "episode", "score", "goal_reached", "steps", "elapsed_s", "avg_reward_per_step", "seed",
)


class EpisodeLogger(BaseCallback):
    """Writes one CSV row per finished episode of any of the vec env's copies, from the step's
    rewards/dones/infos (the same locals on- and off-policy SB3 algorithms expose), and stops
    training after ``max_episodes`` if set. ``elapsed_s`` is the episode's wall-clock time."""

    def __init__(self, path: Path, seed: int, max_episodes: int = 0) -> None:
        super().__init__(verbose=0)
        self.path = Path(path)
        self.seed = seed
        self.max_episodes = max_episodes
        self.n_episodes = 0
        self.n_success = 0
        self._file: Any = None

    def _on_training_start(self) -> None:
        n = self.training_env.num_envs
        self._score = np.zeros(n)
        self._steps = np.zeros(n, dtype=np.int64)
        self._t0 = np.full(n, time.perf_counter())
        self._file = self.path.open("w", newline="")
        self._writer = csv.writer(self._file)
        self._writer.writerow(EPISODE_FIELDS)

    def _on_step(self) -> bool:
        rewards = np.asarray(self.locals["rewards"], dtype=np.float64).reshape(-1)
        dones = np.asarray(self.locals["dones"], dtype=bool).reshape(-1)
        infos = self.locals["infos"]
        self._score += rewards
        self._steps += 1
        now = time.perf_counter()
        for i in np.flatnonzero(dones):
            if self.max_episodes and self.n_episodes >= self.max_episodes:
                break
            self.n_episodes += 1
            success = bool(infos[i].get("success", False))
            self.n_success += success
            steps = int(self._steps[i])
            self._writer.writerow([
                self.n_episodes, f"{self._score[i]:.6g}", int(success), steps,
                f"{now - self._t0[i]:.6g}", f"{self._score[i] / max(steps, 1):.6g}", self.seed,
            ])
            self._score[i] = 0.0
            self._steps[i] = 0
            self._t0[i] = now
        if dones.any():
            self._file.flush()
            self.logger.record("kfrl/episodes", self.n_episodes)
            self.logger.record("kfrl/success_rate", self.n_success / max(self.n_episodes, 1))
        return not (self.max_episodes and self.n_episodes >= self.max_episodes)

    def _on_training_end(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

"""Proportional prioritized experience replay (Schaul et al. 2016; the thesis' ch. 4.2.3).

``P(i) = p_i^alpha / sum_k p_k^alpha`` with ``p_i = |delta_i| + eps``; new transitions enter at the
largest priority seen so far, so each is replayed at least once soon. Importance-sampling weights
``w_i = (N P(i))^-beta``, divided by the largest weight in the batch (the thesis' normalisation),
correct the bias; ``beta`` is annealed from ``beta0`` to 1 by the algorithm through
:meth:`PrioritizedReplayBuffer.anneal_beta`.

With ``n_envs`` parallel environments SB3 stores transitions as ``[pos, env]``; the sum tree has
one leaf per cell, ``leaf = pos * n_envs + env``, so every transition has its own priority.
"""

from __future__ import annotations

import logging
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.vec_env import VecNormalize

from training.algos.sum_tree import SumTree

logger = logging.getLogger(__name__)


class PrioritizedReplayBufferSamples(NamedTuple):
    """SB3's ``ReplayBufferSamples`` plus what a prioritized update needs."""

    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    discounts: th.Tensor | None
    #: importance-sampling weights, shape (batch, 1), max 1
    weights: th.Tensor
    #: sum-tree leaves of the sampled transitions, to hand back to ``update_priorities``
    leaf_indices: np.ndarray


def importance_weights(
    probabilities: np.ndarray, n_transitions: int, beta: float
) -> np.ndarray:
    """``(N P(i))^-beta / max_j (N P(j))^-beta`` over one batch."""
    weights = (n_transitions * np.asarray(probabilities, dtype=np.float64)) ** (-beta)
    return weights / weights.max()


class PrioritizedReplayBuffer(ReplayBuffer):
    """A drop-in ``ReplayBuffer`` whose ``sample`` is proportional to priority.

    :param alpha: how much prioritization is used, 0 = uniform (thesis 0.6)
    :param beta0: initial importance-sampling exponent (thesis 0.1), annealed to 1
    :param eps: added to |TD error| so no transition has zero probability
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        alpha: float = 0.6,
        beta0: float = 0.1,
        eps: float = 1e-6,
    ) -> None:
        if optimize_memory_usage:
            # The memory-saving layout makes the slot at ``pos`` invalid, which would need a
            # zero priority that moves every step; not worth it for the buffers we use.
            raise ValueError("optimize_memory_usage: must be False for PrioritizedReplayBuffer")
        if not 0.0 <= alpha <= 1.0:
            raise ValueError(f"alpha: must be in [0, 1], got {alpha}")
        if not 0.0 <= beta0 <= 1.0:
            raise ValueError(f"beta0: must be in [0, 1], got {beta0}")
        if not eps > 0.0:
            raise ValueError(f"eps: must be > 0, got {eps}")
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=False,
            handle_timeout_termination=handle_timeout_termination,
        )
        self.alpha = float(alpha)
        self.beta0 = float(beta0)
        self.beta = float(beta0)
        self.eps = float(eps)
        self.tree = SumTree(self.buffer_size * self.n_envs)
        # Raw priority (|delta| + eps, before the alpha power) given to new transitions.
        self.max_priority = 1.0

    def anneal_beta(self, progress: float) -> float:
        """Set beta linearly from beta0 (progress 0) to 1 (progress 1); returns it."""
        progress = min(max(float(progress), 0.0), 1.0)
        self.beta = self.beta0 + (1.0 - self.beta0) * progress
        return self.beta

    def n_transitions(self) -> int:
        return self.size() * self.n_envs

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        pos = self.pos
        super().add(obs, next_obs, action, reward, done, infos)
        leaves = pos * self.n_envs + np.arange(self.n_envs)
        self.tree.update(leaves, self.max_priority**self.alpha)

    def sample(  # type: ignore[override]
        self, batch_size: int, env: VecNormalize | None = None
    ) -> PrioritizedReplayBufferSamples:
        leaves = self.tree.sample_stratified(batch_size)
        return self._get_prioritized_samples(leaves, env)

    def _get_prioritized_samples(
        self, leaves: np.ndarray, env: VecNormalize | None = None
    ) -> PrioritizedReplayBufferSamples:
        batch_inds, env_inds = np.divmod(leaves, self.n_envs)
        probabilities = self.tree[leaves] / self.tree.total
        weights = importance_weights(probabilities, self.n_transitions(), self.beta)
        data = (
            self._normalize_obs(self.observations[batch_inds, env_inds, :], env),
            self.actions[batch_inds, env_inds, :],
            self._normalize_obs(self.next_observations[batch_inds, env_inds, :], env),
            # Timeouts are not terminal: bootstrap through them, as ReplayBuffer does.
            (self.dones[batch_inds, env_inds] * (1 - self.timeouts[batch_inds, env_inds])).reshape(
                -1, 1
            ),
            self._normalize_reward(self.rewards[batch_inds, env_inds].reshape(-1, 1), env),
        )
        tensors = tuple(map(self.to_torch, data))
        return PrioritizedReplayBufferSamples(
            *tensors,
            discounts=None,
            weights=self.to_torch(weights.astype(np.float32).reshape(-1, 1)),
            leaf_indices=leaves,
        )

    def update_priorities(self, leaf_indices: np.ndarray, td_errors: np.ndarray) -> None:
        """Priorities ``|delta| + eps`` for the transitions of a sampled batch."""
        priorities = np.abs(np.asarray(td_errors, dtype=np.float64).reshape(-1)) + self.eps
        if not np.all(np.isfinite(priorities)):
            raise ValueError("td_errors: must be finite (a diverged Q-network?)")
        self.max_priority = max(self.max_priority, float(priorities.max()))
        self.tree.update(leaf_indices, priorities**self.alpha)

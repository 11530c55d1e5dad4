"""Dueling Double DQN (D3QN) and Double DQN with prioritized replay (PERDQN) on top of SB3's DQN.

Only ``train()`` differs from SB3's DQN; collection, exploration, target updates, logging, save and
load are SB3's own.

- Double DQN (van Hasselt et al. 2016; the thesis' eq. 2.7 as its text describes it): the online
  network picks ``a* = argmax_a' Q(s', a'; theta)``, the target network scores it,
  ``y = r + gamma (1 - done) Q(s', a*; theta^-)``. This curbs the max operator's overestimation.
- Dueling head (Wang et al. 2016; eq. 2.9): ``Q = V + A - mean_a A`` over a shared trunk.
- PERDQN follows the thesis' listing 4.3, whose network is ``FCQ`` (a plain Q-network), so
  ``"MlpPolicy"`` means the plain network there; pass ``"DuelingMlpPolicy"`` for the dueling head.
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, create_mlp
from stable_baselines3.common.type_aliases import PyTorchObs
from stable_baselines3.dqn.policies import DQNPolicy, QNetwork
from torch import nn
from torch.nn import functional as F

from training.algos.per import PrioritizedReplayBuffer, PrioritizedReplayBufferSamples

LossKind = Literal["huber", "mse"]


def dueling_aggregate(value: th.Tensor, advantage: th.Tensor) -> th.Tensor:
    """Eq. 2.9: ``Q(s, a) = V(s) + A(s, a) - mean_a' A(s, a')``; value (B, 1), advantage (B, nA).

    Subtracting the mean makes V and A identifiable (any constant could move between them).
    """
    return value + advantage - advantage.mean(dim=1, keepdim=True)


class DuelingQNetwork(QNetwork):
    """Shared MLP trunk, then a value stream V(s) and an advantage stream A(s, a).

    ``net_arch`` is the trunk; ``stream_arch`` the hidden layers of each stream (empty: each
    stream is one linear layer, as the thesis' ``FCDuelingQ``).
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Discrete,
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        net_arch: list[int] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        stream_arch: list[int] | None = None,
    ) -> None:
        # Skip QNetwork.__init__: it would build a plain Q head we do not use.
        BasePolicy.__init__(
            self,
            observation_space,
            action_space,
            features_extractor=features_extractor,
            normalize_images=normalize_images,
        )
        self.net_arch = [64, 64] if net_arch is None else list(net_arch)
        self.stream_arch = [] if stream_arch is None else list(stream_arch)
        self.activation_fn = activation_fn
        self.features_dim = features_dim
        n_actions = int(self.action_space.n)
        trunk = create_mlp(features_dim, -1, self.net_arch, activation_fn)
        trunk_dim = self.net_arch[-1] if self.net_arch else features_dim
        self.trunk = nn.Sequential(*trunk)
        self.value_stream = nn.Sequential(*create_mlp(trunk_dim, 1, self.stream_arch, activation_fn))
        self.advantage_stream = nn.Sequential(
            *create_mlp(trunk_dim, n_actions, self.stream_arch, activation_fn)
        )

    def forward(self, obs: PyTorchObs) -> th.Tensor:
        hidden = self.trunk(self.extract_features(obs, self.features_extractor))
        return dueling_aggregate(self.value_stream(hidden), self.advantage_stream(hidden))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data["stream_arch"] = self.stream_arch
        return data


class DuelingDQNPolicy(DQNPolicy):
    """SB3's ``DQNPolicy`` (online + target network) with :class:`DuelingQNetwork` for both."""

    def __init__(self, *args: Any, stream_arch: list[int] | None = None, **kwargs: Any) -> None:
        # Set before super().__init__, which builds the networks through make_q_net.
        self.stream_arch = [] if stream_arch is None else list(stream_arch)
        super().__init__(*args, **kwargs)

    def make_q_net(self) -> DuelingQNetwork:
        net_args = self._update_features_extractor(self.net_args, features_extractor=None)
        return DuelingQNetwork(**net_args, stream_arch=self.stream_arch).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data["stream_arch"] = self.stream_arch
        return data


def double_dqn_targets(
    q_net: nn.Module,
    q_net_target: nn.Module,
    next_observations: th.Tensor,
    rewards: th.Tensor,
    dones: th.Tensor,
    discounts: th.Tensor | float,
) -> th.Tensor:
    """``r + discount (1 - done) Q_target(s', argmax_a' Q_online(s', a'))``, shape (B, 1)."""
    with th.no_grad():
        next_actions = q_net(next_observations).argmax(dim=1, keepdim=True)
        next_q = th.gather(q_net_target(next_observations), dim=1, index=next_actions)
        return rewards + (1 - dones) * discounts * next_q


class _DoubleDQN(DQN):
    """SB3's DQN with double-DQN targets, an optional MSE loss and PER hooks in ``train()``."""

    def __init__(self, *args: Any, loss: LossKind = "huber", **kwargs: Any) -> None:
        if loss not in ("huber", "mse"):
            raise ValueError(f"loss: must be 'huber' or 'mse', got {loss!r}")
        self.loss = loss
        super().__init__(*args, **kwargs)

    def _elementwise_loss(self, current: th.Tensor, target: th.Tensor) -> th.Tensor:
        if self.loss == "mse":
            return F.mse_loss(current, target, reduction="none")
        return F.smooth_l1_loss(current, target, reduction="none")

    def _before_updates(self) -> None:
        """Hook for buffers that track training progress (PER's beta)."""

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        self._before_updates()

        losses = []
        for _ in range(gradient_steps):
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            discounts = replay_data.discounts if replay_data.discounts is not None else self.gamma
            target_q_values = double_dqn_targets(
                self.q_net,
                self.q_net_target,
                replay_data.next_observations,
                replay_data.rewards,
                replay_data.dones,
                discounts,
            )
            current_q_values = th.gather(
                self.q_net(replay_data.observations), dim=1, index=replay_data.actions.long()
            )
            elementwise = self._elementwise_loss(current_q_values, target_q_values)
            if isinstance(replay_data, PrioritizedReplayBufferSamples):
                loss = (replay_data.weights * elementwise).mean()
                td_errors = (target_q_values - current_q_values).detach().cpu().numpy()
                self.replay_buffer.update_priorities(replay_data.leaf_indices, td_errors)  # type: ignore[union-attr]
            else:
                loss = elementwise.mean()
            losses.append(loss.item())

            self.policy.optimizer.zero_grad()
            loss.backward()
            th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()

        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", np.mean(losses))


class D3QN(_DoubleDQN):
    """Dueling Double DQN: ``D3QN("MlpPolicy", env)`` uses :class:`DuelingDQNPolicy`."""

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": DuelingDQNPolicy,
        "DuelingMlpPolicy": DuelingDQNPolicy,
    }


class PERDQN(_DoubleDQN):
    """Double DQN with proportional prioritized replay (listing 4.3).

    ``replay_buffer_kwargs`` reach :class:`PrioritizedReplayBuffer` (``alpha``, ``beta0``,
    ``eps``); beta goes linearly from beta0 to 1 over the ``learn()`` budget.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": DQNPolicy,
        "DuelingMlpPolicy": DuelingDQNPolicy,
    }

    def __init__(
        self,
        *args: Any,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        n_steps: int = 1,
        **kwargs: Any,
    ) -> None:
        replay_buffer_class = replay_buffer_class or PrioritizedReplayBuffer
        if not issubclass(replay_buffer_class, PrioritizedReplayBuffer):
            raise ValueError(
                "replay_buffer_class: must be PrioritizedReplayBuffer or a subclass, "
                f"got {replay_buffer_class.__name__}"
            )
        if n_steps != 1:
            raise ValueError(f"n_steps: PERDQN supports only 1-step returns, got {n_steps}")
        super().__init__(*args, replay_buffer_class=replay_buffer_class, n_steps=n_steps, **kwargs)

    def _before_updates(self) -> None:
        buffer: PrioritizedReplayBuffer = self.replay_buffer  # type: ignore[assignment]
        beta = buffer.anneal_beta(1.0 - self._current_progress_remaining)
        self.logger.record("train/per_beta", beta)

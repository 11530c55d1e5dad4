"""The torch graphs ``kfrl-export`` writes: a policy's export head (``AlgoSpec.head``) behind an
optional observation normalisation, mapping a raw contract observation to the daemon's outputs.

| head | algorithms | outputs |
|---|---|---|
| ``sac_actor`` | SAC | ``tanh(mean)`` rescaled to the action Box -> ``action`` |
| ``actor`` | TD3, DDPG | the deterministic actor (ends in tanh), rescaled -> ``action`` |
| ``on_policy`` | PPO | the mean clipped to the Box, or the logits' argmax if discrete -> ``action`` |
| ``q`` | DQN, D3QN, PER | the argmax ``action`` (int64) and ``q_values`` |
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from onboard.contract import Scenario
from onboard.policy import ACTION_NAME, Q_VALUES_NAME
from training.algos.registry import spec

#: (mean, var, epsilon, clip) of a VecNormalize's observation statistics
ObsStats = tuple[np.ndarray, np.ndarray, float, float]


class ExportError(RuntimeError):
    """The export cannot proceed (bad input); the CLI exits 2 with this message."""


class ObsNormalize(nn.Module):
    """VecNormalize's ``clip((obs - mean) / sqrt(var + eps), -clip, clip)`` as a graph op."""

    def __init__(self, mean: np.ndarray, var: np.ndarray, epsilon: float, clip: float) -> None:
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(np.sqrt(var + epsilon), dtype=torch.float32))
        self.clip = float(clip)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.clamp((obs - self.mean) / self.std, -self.clip, self.clip)


class _BoxRescale(nn.Module):
    """SB3's ``unscale_action``: [-1, 1] -> [low, high]."""

    def __init__(self, low: np.ndarray, high: np.ndarray) -> None:
        super().__init__()
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32))

    def forward(self, a: torch.Tensor) -> torch.Tensor:
        return self.low + 0.5 * (a + 1.0) * (self.high - self.low)


class SquashedActorPolicy(nn.Module):
    """SAC (``tanh(mean)``, ``sac=True``) or TD3/DDPG (``mu`` ends in tanh), then SB3's
    rescaling."""

    def __init__(self, model: Any, sac: bool) -> None:
        super().__init__()
        self.actor = model.policy.actor
        self.is_sac = sac
        space = model.action_space
        self.rescale = _BoxRescale(space.low, space.high)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if self.is_sac:
            mean, _log_std, _kw = self.actor.get_action_dist_params(obs)
            a = torch.tanh(mean)
        else:
            a = self.actor(obs)
        return self.rescale(a)


class OnPolicyMean(nn.Module):
    """PPO: the mean action clipped to the Box, or the argmax of the logits if discrete."""

    def __init__(self, model: Any, discrete: bool) -> None:
        super().__init__()
        self.policy = model.policy
        self.discrete = discrete
        if not discrete:
            space = model.action_space
            self.register_buffer("low", torch.as_tensor(space.low, dtype=torch.float32))
            self.register_buffer("high", torch.as_tensor(space.high, dtype=torch.float32))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        p = self.policy
        features = p.extract_features(obs, p.pi_features_extractor)
        out = p.action_net(p.mlp_extractor.forward_actor(features))
        if self.discrete:
            return torch.argmax(out, dim=1)
        if p.squash_output:
            out = torch.tanh(out)
        return torch.maximum(torch.minimum(out, self.high), self.low)


class QArgmax(nn.Module):
    """DQN family: (argmax action int64 [B], Q-values [B, n])."""

    def __init__(self, model: Any) -> None:
        super().__init__()
        self.q_net = model.q_net

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        q = self.q_net(obs)
        return torch.argmax(q, dim=1), q


class ExportedPolicy(nn.Module):
    """Raw contract observation -> outputs; optional normalisation in front."""

    def __init__(self, core: nn.Module, norm: ObsNormalize | None) -> None:
        super().__init__()
        self.core = core
        self.norm = norm

    def forward(self, obs: torch.Tensor) -> Any:
        if self.norm is not None:
            obs = self.norm(obs)
        return self.core(obs)


def build_module(model: Any, algo: str, sc: Scenario, source: Path,
                 obs_stats: ObsStats | None = None) -> tuple[ExportedPolicy, list[str]]:
    """The torch module to export and its output names: the registry's export head for
    ``algo``, behind the observation normalisation ``obs_stats`` if given. ``source`` names the
    checkpoint in errors."""
    obs_shape = tuple(model.observation_space.shape or ())
    if obs_shape != (sc.obs_dim,):
        raise ExportError(f"{source}: observation space shape {obs_shape}, scenario "
                          f"{sc.name} needs ({sc.obs_dim},)")
    discrete_space = hasattr(model.action_space, "n")
    if discrete_space != (sc.actions == "discrete"):
        raise ExportError(f"{source}: action space {model.action_space} does not fit "
                          f"scenario {sc.name} ({sc.actions})")
    n_act = int(model.action_space.n) if discrete_space else int(model.action_space.shape[0])
    if n_act != sc.act_dim:
        raise ExportError(f"{source}: {n_act} actions, scenario {sc.name} needs {sc.act_dim}")
    head = spec(algo).head
    core: nn.Module
    if head == "q":
        core, names = QArgmax(model), [ACTION_NAME, Q_VALUES_NAME]
    elif head == "on_policy":
        core, names = OnPolicyMean(model, discrete_space), [ACTION_NAME]
    else:
        core, names = SquashedActorPolicy(model, sac=head == "sac_actor"), [ACTION_NAME]
    norm = ObsNormalize(*obs_stats) if obs_stats is not None else None
    module = ExportedPolicy(core, norm).eval()
    for p in module.parameters():
        p.requires_grad_(False)
    return module, names

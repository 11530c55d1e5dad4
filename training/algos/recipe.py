"""The from-scratch recipe's training-side pieces for any SB3 algorithm (PPO, SAC, TD3, DDPG).

docs/training.md ("Why from-scratch RL learned nothing") found three causes, and these are their
fixes, carried from the fast trainer (``training.algos.vecppo``) to SB3's own algorithms:

* ``DirectionFeatures`` (vecppo's; in ``policy_kwargs``): the network also sees the unit vector
  and the log distance of the observation's position part. It is a fixed function inside the
  actor, so an exported actor still takes only the contract observation.
* a unit-direction actor mean. The contract flies only the action's *direction* (the env clips
  each component to [-1, 1], then normalises: ``onboard.contract.action_to_velocity_batch``), so
  a fresh actor's near-zero mean makes every commanded direction pure noise.
  PPO: vecppo's ``DirectionPolicy``. SAC: ``DirectionSACPolicy`` puts the Gaussian mean *before*
  the tanh squash on a sphere of radius ``MEAN_RADIUS`` (tanh of a unit vector keeps its
  direction up to the per-component squash and stays off the saturated tails, where SAC's
  log-prob correction blows up). TD3 / DDPG: ``DirectionTD3Policy`` does the same before the
  deterministic actor's tanh. The projection sits inside the actor's ``mu``, so the export
  heads (``training.export_graph``) see it unchanged.
* ``ProgressShaping``, a VecEnv wrapper: potential-based shaping (phi = -``progress_weight`` x
  the distance left along the gates; the env's own progress reward is ``d_prev - d``) and a
  constant ``step_cost`` (off-policy only: against hovering) on non-terminal steps only, the
  +-30 terminal steps unchanged, then every reward times ``reward_scale``. The unshaped reward
  stays in ``info[RAW_REWARD_KEY]``, which ``ScoreLogger`` writes to episodes.csv, so scores
  and success rates stay the thesis' numbers.
  Held-out evaluation builds its own, unwrapped envs: the task is unchanged.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.sac.policies import Actor as SACActor
from stable_baselines3.sac.policies import SACPolicy
from stable_baselines3.td3.policies import Actor as TD3Actor
from stable_baselines3.td3.policies import TD3Policy
from torch import nn

from training.algos.vecppo import DirectionFeatures, DirectionPolicy
from training.episodes import EpisodeLogger

__all__ = [
    "RAW_REWARD_KEY",
    "SHAPING_KEYS",
    "DirectionFeatures",
    "DirectionPolicy",
    "DirectionSACPolicy",
    "DirectionTD3Policy",
    "ProgressShaping",
    "ScoreLogger",
    "shaped",
    "split_shaping",
]

#: the info key holding the env's own (unshaped, unscaled) reward of the step
RAW_REWARD_KEY = "kfrl_raw_reward"
#: hparams that configure ``ProgressShaping`` instead of the algorithm's constructor
SHAPING_KEYS = ("reward_scale", "progress_weight", "step_cost")
#: radius of the pre-squash mean: tanh(1) = 0.76, off the saturated tails
MEAN_RADIUS = 1.0


class ProgressShaping(VecEnvWrapper):
    """``reward_scale`` x (r + ``progress_weight`` x r - ``step_cost``) on steps that did not end
    the episode in a collision or a success (time-limit truncations count as not ended),
    ``reward_scale`` x r on those that did. The env's non-terminal r is the progress
    ``d_prev - d`` along the gates in order, so the bonus is potential-based (gamma taken as 1,
    as vecppo). ``step_cost`` is not: it makes hovering in front of a gate until the time limit
    (worth 0 under the potential) cost ``step_cost / (1 - gamma)``."""

    def __init__(self, venv: VecEnv, reward_scale: float = 1.0, progress_weight: float = 0.0,
                 step_cost: float = 0.0) -> None:
        if not (np.isfinite(reward_scale) and reward_scale > 0.0):
            raise ValueError(f"reward_scale: must be a finite number > 0, got {reward_scale}")
        if not (np.isfinite(progress_weight) and progress_weight >= 0.0):
            raise ValueError(f"progress_weight: must be a finite number >= 0, got "
                             f"{progress_weight}")
        if not (np.isfinite(step_cost) and step_cost >= 0.0):
            raise ValueError(f"step_cost: must be a finite number >= 0, got {step_cost}")
        super().__init__(venv)
        self.reward_scale = float(reward_scale)
        self.progress_weight = float(progress_weight)
        self.step_cost = float(step_cost)

    def reset(self) -> Any:
        return self.venv.reset()

    def step_wait(self) -> Any:
        obs, rewards, dones, infos = self.venv.step_wait()
        raw = np.asarray(rewards, dtype=np.float64)
        ended = np.array([bool(d) and not info.get("TimeLimit.truncated", False)
                          for d, info in zip(dones, infos, strict=True)])
        shaped = raw + np.where(ended, 0.0, self.progress_weight * raw - self.step_cost)
        for info, r in zip(infos, raw, strict=True):
            info[RAW_REWARD_KEY] = float(r)
        return obs, (self.reward_scale * shaped).astype(np.float32), dones, infos


def split_shaping(hp: dict[str, Any]) -> tuple[dict[str, Any], dict[str, float]]:
    """(constructor kwargs, ``ProgressShaping`` kwargs): ``SHAPING_KEYS`` move to the second."""
    hp = dict(hp)
    return hp, {k: float(hp.pop(k)) for k in SHAPING_KEYS if k in hp}


def shaped(venv: VecEnv, hp: dict[str, Any]) -> tuple[ProgressShaping, dict[str, Any]]:
    """``venv`` in a ``ProgressShaping`` configured by ``hp``'s ``SHAPING_KEYS``, and the rest
    of ``hp`` (the constructor's kwargs)."""
    hp, shaping = split_shaping(hp)
    return ProgressShaping(venv, **shaping), hp


class ScoreLogger(EpisodeLogger):
    """``EpisodeLogger`` that scores the env's own rewards when a ``ProgressShaping`` wrapper put
    them in the infos (the learner's rewards are shaped and scaled); the same otherwise."""

    def _on_step(self) -> bool:
        infos = self.locals["infos"]
        if infos and RAW_REWARD_KEY in infos[0]:
            self.locals["rewards"] = np.array([i[RAW_REWARD_KEY] for i in infos])
        return super()._on_step()


class ScaledUnit(nn.Module):
    """x -> ``radius`` x x / |x| over the last axis."""

    def __init__(self, radius: float = MEAN_RADIUS) -> None:
        super().__init__()
        self.radius = float(radius)

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.radius * x / th.sqrt((x * x).sum(dim=-1, keepdim=True) + 1e-6)


class DirectionSACPolicy(SACPolicy):
    """SAC's policy with the squashed Gaussian's mean on a sphere of radius ``MEAN_RADIUS``
    (before tanh). The log-std head is SAC's own."""

    def make_actor(self, features_extractor: Any = None) -> SACActor:
        actor = super().make_actor(features_extractor)
        if not actor.use_sde:
            actor.mu = nn.Sequential(actor.mu, ScaledUnit()).to(self.device)
        return actor


class DirectionTD3Policy(TD3Policy):
    """TD3 / DDPG's policy with the deterministic actor's pre-tanh output on a sphere of radius
    ``MEAN_RADIUS``; the target actor is built the same way, so it copies the weights as is."""

    def make_actor(self, features_extractor: Any = None) -> TD3Actor:
        actor = super().make_actor(features_extractor)
        *body, squash = list(actor.mu)
        actor.mu = nn.Sequential(*body, ScaledUnit(), squash).to(self.device)
        return actor

"""The thesis' hyperparameters (listings 4.1-4.7) as Stable-Baselines3 constructor kwargs.

``thesis_hparams(algo, dims)`` returns the kwargs for ``algo_class(algo)(policy, env, **kwargs)``
(``training.algos.registry``)
with ``policy="MlpPolicy"`` for every algorithm (for ``d3qn`` that alias is the dueling network).
Where SB3 cannot say what a listing says, or a listing value cannot be used as written, the
closest expression is chosen and the reason is recorded in ``DEVIATIONS`` (the training README
quotes it). Schedules defined in environment steps by the thesis (``decay_steps``) are mapped
onto SB3's progress-based schedules through ``total_timesteps``, so pass the real budget.

Which listing backs which entry:

| algo | 2d           | 3d           |
|------|--------------|--------------|
| ddpg | 4.1          | 4.5          |
| td3  | 4.1 + TD3    | 4.5 + TD3    |
| sac  | 4.6 (no 2D)  | 4.6          |
| ppo  | 4.4          | 4.7          |
| dqn  | 4.2, plain   | (discrete)   |
| d3qn | 4.2          | (discrete)   |
| per  | 4.3          | (discrete)   |

The discrete algorithms have no 3D entry: the contract makes 3D continuous only.

``recipe_hparams(algo, dims)`` is the from-scratch recipe for PPO, SAC, TD3 and DDPG in 3D
(docs/training.md, "SB3 algorithms from scratch"): what ``kfrl-train`` uses for PPO unless
``--hparams thesis``; SAC, TD3 and DDPG default to their protocol set, the recipe over few
copies (the registry's ``_off_policy``). Its ``reward_scale`` and ``progress_weight`` configure the
``training.algos.recipe.ProgressShaping`` wrapper, not the constructor; the policy classes that
go with it are the registry's.

``protocol_hparams(algo, dims)`` is ``--hparams protocol``: from scratch (the recipe's pieces, no
oracle), set for the thesis protocol, success over the first 1000 training episodes
(docs/results.md, "From scratch"). PPO in 3D is the recipe with 16 copies of 32 steps, 128-sample
minibatches, a learning rate decaying from 1e-3 and a wider initial action noise; PPO, D3QN and
PER in 2D get their own sets (``DirectionFeatures`` over the 2D position, the recipe's shaping).
SAC, TD3 and DDPG in 3D are the off-policy recipe with ``PROTOCOL_OFF_POLICY`` (few copies, many
updates per env step; SAC also a higher target entropy).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.noise import NormalActionNoise
from torch import nn

from training.algos.per import PrioritizedReplayBuffer

#: The algorithms with a thesis listing; the value-based ones are discrete (2D only).
LISTED_ALGOS: tuple[str, ...] = ("ddpg", "td3", "sac", "ppo", "dqn", "d3qn", "per")
_VALUE_BASED: frozenset[str] = frozenset({"dqn", "d3qn", "per"})
_OFF_POLICY: frozenset[str] = frozenset({"sac", "td3", "ddpg"})
#: The thesis trained 1000 episodes of at most 1000 steps: at most 1e6 steps.
DEFAULT_TOTAL_TIMESTEPS = 1_000_000

DEVIATIONS: dict[str, list[str]] = {
    "ddpg": [
        "One learning rate for actor and critic (SB3 shares it): the critic's value_optimizer_lr "
        "(2D 3e-4, 3D 5e-4) is used; the thesis' actor rate (2D 3e-5, 3D 3e-4) is not expressible.",
        "NormalNoiseStrategy(exploration_noise_ratio=0.1) becomes NormalActionNoise with sigma 0.1 "
        "in SB3's [-1, 1] action scale (= 0.1 x the action bound, as the ratio means).",
        "n_warmup_batches becomes learning_starts = n_warmup_batches x batch_size steps.",
    ],
    "td3": [
        "The thesis has no TD3 listing (ch. 2 only): the DDPG listings (4.1 / 4.5) are used, plus "
        "Fujimoto et al.'s policy_delay=2, target_policy_noise=0.2, target_noise_clip=0.5.",
        "As DDPG: one learning rate (the critic's), noise sigma 0.1, learning_starts from "
        "n_warmup_batches.",
    ],
    "sac": [
        "No 2D SAC listing: 2D uses listing 4.6 (3D) unchanged.",
        "One learning rate for actor, critics and temperature (SB3 shares it): the critic's 5e-4 "
        "is used; the thesis' actor rate 3e-4 is not expressible.",
        "Temperature auto-tuned with target entropy -dim(A) (SB3 'auto'); the listing names none.",
    ],
    "ppo": [
        "One optimizer and learning rate for policy and value (SB3's shared loss with "
        "vf_coef=0.5): the policy's 3e-4 is used; the value rate 5e-4 is not expressible.",
        "Rollouts are fixed-length: n_steps = max_buffer_episodes x max_buffer_episode_steps "
        "(2D 16 x 1000, 3D 6 x 1000) split over n_envs, instead of whole episodes.",
        "policy/value_sample_ratio (a random 0.8 / 0.9 share per epoch, one gradient step) becomes "
        "one full-batch gradient step per epoch (batch_size = rollout size).",
        "policy_stopping_kl=0.02 becomes target_kl=0.02/1.5, because SB3 stops at 1.5 x target_kl; "
        "SB3 stops the joint update, the thesis only the policy's.",
        "value_stopping_mse=25 has no SB3 equivalent and is dropped.",
        "2D: the listing's tau=0.01 reads as GAE lambda, which would reduce advantages to "
        "one-step TD errors; it looks copied from the DDPG soft-update tau, so the 3D listing's "
        "0.97 is used.",
        "3D: StepLR(step_size=30, gamma=0.96) is read as per PPO update (rollout) and expressed as "
        "a step-decay learning-rate schedule over the budget.",
        "ReLU hidden activations (the thesis' FC networks) instead of SB3's default tanh.",
    ],
    "dqn": [
        "No plain-DQN listing: listing 4.2 (D3QN) with a plain Q-network and SB3's DQN targets "
        "(no double DQN, Huber loss since SB3's DQN has no MSE option).",
        "EGreedyExpStrategy (exponential epsilon decay over decay_steps) becomes SB3's linear "
        "decay with exploration_fraction = decay_steps / total_timesteps.",
        "LR_ExpStrategy becomes an exponential learning-rate schedule from init_lr to min_lr over "
        "decay_steps, mapped through total_timesteps; SB3 updates it once per train() call.",
    ],
    "d3qn": [
        "EGreedyExpStrategy (exponential epsilon decay over decay_steps) becomes SB3's linear "
        "decay with exploration_fraction = decay_steps / total_timesteps.",
        "LR_ExpStrategy becomes an exponential learning-rate schedule from init_lr to min_lr over "
        "decay_steps, mapped through total_timesteps.",
        "max_gradient_norm=inf: no clipping (SB3 default is 10); loss MSE as the thesis' code "
        "(SB3 DQN's default is Huber).",
        "n_warmup_batches=1 becomes learning_starts = batch_size steps.",
    ],
    "per": [
        "Listing 4.3 names FCQ, so the network is a plain Q-network with double-DQN targets "
        "(not dueling); pass policy='DuelingMlpPolicy' for the dueling head of eq. 2.10.",
        "beta_rate=0.99997 (beta0 / beta_rate^t, reaching 1 after ~77k updates) becomes a linear "
        "anneal from beta0=0.1 to 1 over the learn() budget.",
        "Epsilon and learning-rate schedules as for d3qn (linear epsilon, exponential lr).",
        "batch_size=6000 is kept as listed; it is slow on a CPU (a forward/backward pass over "
        "6000 x 512 x 512 per step), lower it for quick runs.",
    ],
}


def _timestep(progress_remaining: float, total_timesteps: int) -> int:
    # SB3 passes 1 - num_timesteps / total; rounding recovers the integer step exactly, where
    # the raw product would put e.g. step 10 at 9.999999 and miss a step boundary.
    return round((1.0 - progress_remaining) * total_timesteps)


@dataclass(frozen=True)
class ExpDecaySchedule:
    """A learning rate going exponentially from ``initial`` to ``final`` over ``decay_steps``.

    SB3 calls schedules with ``progress_remaining`` (1 -> 0); the step is recovered from the
    budget. A frozen dataclass pickles, so SB3's save and load keep it.
    """

    initial: float
    final: float
    decay_steps: int
    total_timesteps: int

    def __post_init__(self) -> None:
        if not (self.initial > 0.0 and self.final > 0.0):
            raise ValueError(f"initial, final: must be > 0, got {self.initial}, {self.final}")
        if self.decay_steps < 1 or self.total_timesteps < 1:
            raise ValueError("decay_steps, total_timesteps: must be >= 1")

    def __call__(self, progress_remaining: float) -> float:
        step = _timestep(progress_remaining, self.total_timesteps)
        fraction = min(max(step / self.decay_steps, 0.0), 1.0)
        return self.initial * (self.final / self.initial) ** fraction


@dataclass(frozen=True)
class StepDecaySchedule:
    """``initial * gamma ** floor(step / step_every_steps)``, like torch's StepLR."""

    initial: float
    gamma: float
    step_every_steps: int
    total_timesteps: int

    def __post_init__(self) -> None:
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma: must be in (0, 1], got {self.gamma}")
        if self.step_every_steps < 1 or self.total_timesteps < 1:
            raise ValueError("step_every_steps, total_timesteps: must be >= 1")

    def __call__(self, progress_remaining: float) -> float:
        step = max(_timestep(progress_remaining, self.total_timesteps), 0)
        return self.initial * self.gamma ** math.floor(step / self.step_every_steps)


def _noise(n_actions: int) -> NormalActionNoise:
    return NormalActionNoise(mean=np.zeros(n_actions), sigma=0.1 * np.ones(n_actions))


def _ddpg(dims: str) -> dict[str, Any]:
    hidden, value_lr, buffer, batch, warmup = (
        ([256, 256], 3e-4, 100_000, 512, 1) if dims == "2d" else ([128, 128], 5e-4, 1_000_000, 256, 5)
    )
    return {
        "learning_rate": value_lr,
        "buffer_size": buffer,
        "batch_size": batch,
        "learning_starts": warmup * batch,
        "tau": 0.001,
        "gamma": 0.99,
        "train_freq": 1,
        "gradient_steps": 1,
        "action_noise": _noise(2 if dims == "2d" else 3),
        "policy_kwargs": {
            "net_arch": {"pi": hidden, "qf": hidden},
            "activation_fn": nn.ReLU,
            "optimizer_class": th.optim.Adam,
        },
    }


def _sac() -> dict[str, Any]:
    return {
        "learning_rate": 5e-4,
        "buffer_size": 1_000_000,
        "batch_size": 256,
        "learning_starts": 5 * 256,
        "tau": 0.001,
        "gamma": 0.99,
        "train_freq": 1,
        "gradient_steps": 1,
        "target_update_interval": 1,
        "ent_coef": "auto",
        "target_entropy": "auto",
        "policy_kwargs": {
            "net_arch": {"pi": [128, 128], "qf": [128, 128]},
            "activation_fn": nn.ReLU,
            "optimizer_class": th.optim.Adam,
        },
    }


def _ppo(dims: str, total_timesteps: int, n_envs: int) -> dict[str, Any]:
    two_d = dims == "2d"
    rollout_steps = (16 if two_d else 6) * 1000
    n_steps = math.ceil(rollout_steps / n_envs)
    hidden = [256, 256] if two_d else [128, 128]
    learning_rate: Any = 3e-4
    if not two_d:
        learning_rate = StepDecaySchedule(3e-4, 0.96, 30 * n_steps * n_envs, total_timesteps)
    return {
        "learning_rate": learning_rate,
        "n_steps": n_steps,
        "batch_size": n_steps * n_envs,
        "n_epochs": 80 if two_d else 10,
        "gamma": 0.99,
        "gae_lambda": 0.97,
        "clip_range": 0.1,
        "clip_range_vf": None if two_d else 0.1,
        "ent_coef": 0.01 if two_d else 0.015,
        "vf_coef": 0.5,
        "max_grad_norm": float("inf") if two_d else 0.5,
        "target_kl": 0.02 / 1.5,
        "policy_kwargs": {
            "net_arch": {"pi": hidden, "vf": hidden},
            "activation_fn": nn.ReLU,
            "optimizer_class": th.optim.Adam,
        },
    }


def _value_based(algo: str, total_timesteps: int) -> dict[str, Any]:
    per = algo == "per"
    batch = 6000 if per else 512
    decay_steps = 150_000 if per else 100_000
    kwargs: dict[str, Any] = {
        "learning_rate": ExpDecaySchedule(5e-4, 2e-4, 100_000, total_timesteps),
        "buffer_size": 80_000,
        "batch_size": batch,
        "learning_starts": batch,
        "tau": 0.01,
        "target_update_interval": 1,
        "gamma": 0.99 if per else 0.995,
        "train_freq": 1,
        "gradient_steps": 1,
        "exploration_initial_eps": 1.0,
        "exploration_final_eps": 0.1 if per else 0.05,
        "exploration_fraction": min(decay_steps / total_timesteps, 1.0),
        "max_grad_norm": float("inf"),
        "policy_kwargs": {"net_arch": [512, 512], "optimizer_class": th.optim.RMSprop},
    }
    if algo != "dqn":
        kwargs["loss"] = "mse"
    if per:
        kwargs["replay_buffer_class"] = PrioritizedReplayBuffer
        kwargs["replay_buffer_kwargs"] = {"alpha": 0.6, "beta0": 0.1}
    return kwargs


#: The algorithms with a from-scratch recipe (3D only: where it was measured).
RECIPE_ALGOS: tuple[str, ...] = ("ppo", "sac", "td3", "ddpg")
#: The recipe's shaping (``ProgressShaping``): progress x (1 + 3) on live steps, rewards x 0.1
#: for PPO (vecppo's: the value loss shares PPO's gradient). The off-policy algorithms keep the
#: env's scale: SAC's entropy bonus is paid on every step an episode lives, and at x 0.1 it
#: outweighed the +-3 terminals.
RECIPE_SHAPING: dict[str, float] = {"reward_scale": 0.1, "progress_weight": 3.0}
#: They also pay ``step_cost`` per live step, 0.5: with the potential alone, hovering in front of
#: a gate is worth 0 and a failed approach -30, and SAC hovered to the time limit; at 0.2
#: hovering (0.2 / (1 - gamma) = 20) still beat a likely failure (docs/training.md). 0.5 makes
#: it cost 50, more than any collision, while flying at a gate still gains 4 x ~0.15 - 0.5 per
#: step.
RECIPE_SHAPING_OFF_POLICY: dict[str, float] = {"reward_scale": 1.0, "progress_weight": 3.0,
                                               "step_cost": 0.5}
#: n-step returns for the off-policy critics: the +-30 at the gate reaches the states that
#: aimed the approach 3x faster (SAC seed 0's training success passed 0.5 after ~140k steps
#: instead of ~490k).
RECIPE_N_STEPS = 3


def _recipe_ppo() -> dict[str, Any]:
    # The fast trainer's former defaults (10 epochs of 512 over 128 x 16): measured for SB3 PPO
    from training.algos.recipe import DirectionFeatures

    return {
        "n_steps": 16, "batch_size": 512, "n_epochs": 10, "learning_rate": 3e-4,
        "gamma": 0.99, "gae_lambda": 0.95, "clip_range": 0.2, "ent_coef": 0.0,
        "vf_coef": 0.5, "max_grad_norm": 0.5, **RECIPE_SHAPING,
        "policy_kwargs": {"net_arch": [64, 64], "log_std_init": 0.0,
                          "features_extractor_class": DirectionFeatures},
    }


def _recipe_off_policy(algo: str) -> dict[str, Any]:
    from training.algos.recipe import DirectionFeatures

    kwargs: dict[str, Any] = {
        # constant: annealed linearly to 0 over 500k steps, SAC seed 0 froze at 0.747 held-out
        "learning_rate": 3e-4, "buffer_size": 1_000_000, "batch_size": 256,
        "learning_starts": 10_000, "tau": 0.005, "gamma": 0.99,
        # per step of all copies: 2 updates per 32 env steps (the registry's 32 copies)
        "train_freq": 1, "gradient_steps": 2, "n_steps": RECIPE_N_STEPS,
        **RECIPE_SHAPING_OFF_POLICY,
        "policy_kwargs": {"net_arch": [64, 64], "features_extractor_class": DirectionFeatures},
    }
    if algo == "sac":
        kwargs |= {"ent_coef": "auto_0.1", "target_entropy": "auto"}
    else:
        kwargs["action_noise"] = NormalActionNoise(mean=np.zeros(3), sigma=0.2 * np.ones(3))
    if algo == "td3":
        kwargs |= {"policy_delay": 2, "target_policy_noise": 0.2, "target_noise_clip": 0.5}
    return kwargs


#: ``--hparams protocol``: from-scratch sets for the thesis protocol (success over the first
#: 1000 training episodes), where they differ from the recipe.
PROTOCOL_ALGOS: dict[str, tuple[str, ...]] = {"3d": ("ppo", "sac", "td3", "ddpg"),
                                              "2d": ("ppo", "d3qn", "per")}
#: The off-policy protocol sets' copies: few, so the first 1000 episodes get many updates each
PROTOCOL_OFF_POLICY_N_ENVS = 8
#: What the off-policy protocol sets change in the recipe (``_recipe_off_policy``), for the
#: registry's ``PROTOCOL_OFF_POLICY_N_ENVS`` copies: 4 updates per step of the 8 copies (one per
#: 2 env steps, 8x the recipe's), learning from 2000 steps on, 5-step returns, a 1e-3 rate.
PROTOCOL_OFF_POLICY: dict[str, Any] = {"gradient_steps": 4, "learning_starts": 2000,
                                       "n_steps": 5, "learning_rate": 1e-3}
#: SAC's protocol target entropy: -2, between the recipe's 'auto' (-3) and -1, whose noisier
#: training episodes plateaued lower (docs/results.md, "The thesis protocol, off-policy")
PROTOCOL_SAC_TARGET_ENTROPY = -2.0
#: 2D positions are (x, y): ``DirectionFeatures`` normalises those two, not vy
_FEATURES_2D: dict[str, Any] = {"n_pos": 2}


#: PPO's protocol learning rate: 1e-3 decaying to 1e-4 over the first 300k env steps (a constant
#: 1e-3 learnt as fast, then unlearnt: docs/results.md)
PROTOCOL_PPO_LR: tuple[float, float, int] = (1e-3, 1e-4, 300_000)
#: PPO's protocol initial log-std in 3D (std 2.12; the recipe's is 0, std 1): wider noise around
#: the unit-direction mean. The contract flies only the direction, so the noise turns the fresh
#: policy's straight line into a wander: its first episodes live longer and the first success
#: comes sooner in episodes, at the price of env steps and of a final mean policy that flies
#: worse held-out than its sampled one (docs/results.md, "How the PPO protocol set was found":
#: 0.5 keeps the held-out, but clears the thesis on 2 seeds of 5). Learnt from there on.
PROTOCOL_PPO_LOG_STD_INIT = 0.75


def _protocol_ppo(dims: str, total_timesteps: int) -> dict[str, Any]:
    # The recipe, with 4x the gradient steps per sample: 16 copies x 32 steps, 10 epochs of 128.
    # The recipe's 128 x 16 spends its first 1000 episodes before its first success.
    lr = ExpDecaySchedule(*PROTOCOL_PPO_LR, total_timesteps=total_timesteps)
    kwargs = _recipe_ppo() | {"n_steps": 32, "batch_size": 128, "learning_rate": lr}
    kwargs["policy_kwargs"] = kwargs["policy_kwargs"] | {"log_std_init": PROTOCOL_PPO_LOG_STD_INIT}
    if dims == "2d":  # four discrete moves: a categorical head, no Gaussian to initialise
        kwargs["policy_kwargs"] = {"net_arch": [64, 64], "features_extractor_class":
                                   kwargs["policy_kwargs"]["features_extractor_class"],
                                   "features_extractor_kwargs": dict(_FEATURES_2D)}
    return kwargs


def _protocol_off_policy(algo: str) -> dict[str, Any]:
    kwargs = _recipe_off_policy(algo) | PROTOCOL_OFF_POLICY
    if algo == "sac":
        kwargs["target_entropy"] = PROTOCOL_SAC_TARGET_ENTROPY
    return kwargs


def _protocol_q(algo: str, total_timesteps: int) -> dict[str, Any]:
    from training.algos.recipe import DirectionFeatures

    kwargs: dict[str, Any] = {
        "learning_rate": 5e-4, "buffer_size": 100_000, "batch_size": 64, "learning_starts": 1000,
        "tau": 0.01, "target_update_interval": 1, "gamma": 0.99,
        # per step of all copies: 2 updates per 4 env steps (the registry's 4 copies)
        "train_freq": 1, "gradient_steps": 2,
        # epsilon 1 -> 0.02 over the first 20k env steps, whatever the (upper-bound) budget
        "exploration_initial_eps": 1.0, "exploration_final_eps": 0.02,
        "exploration_fraction": min(20_000 / total_timesteps, 1.0),
        **RECIPE_SHAPING,
        "policy_kwargs": {"net_arch": [64, 64], "features_extractor_class": DirectionFeatures,
                          "features_extractor_kwargs": dict(_FEATURES_2D)},
    }
    if algo == "per":
        kwargs["replay_buffer_class"] = PrioritizedReplayBuffer
        kwargs["replay_buffer_kwargs"] = {"alpha": 0.6, "beta0": 0.4}
    return kwargs


def protocol_hparams(algo: str, dims: str, *, total_timesteps: int = DEFAULT_TOTAL_TIMESTEPS,
                     n_envs: int = 1) -> dict[str, Any]:
    """The thesis protocol's from-scratch kwargs for ``algo`` in ``dims`` (``PROTOCOL_ALGOS``),
    with their ``ProgressShaping`` weights; a fresh dict every call."""
    algo, dims = algo.lower(), dims.lower()
    if algo not in PROTOCOL_ALGOS.get(dims, ()):
        raise ValueError(f"algo: the protocol sets cover {PROTOCOL_ALGOS}, got {algo!r} in "
                         f"{dims!r}")
    if total_timesteps < 1:
        raise ValueError(f"total_timesteps: must be >= 1, got {total_timesteps}")
    if algo == "ppo":
        return _protocol_ppo(dims, total_timesteps)
    if algo in _OFF_POLICY:
        return _protocol_off_policy(algo)
    return _protocol_q(algo, total_timesteps)


def recipe_hparams(algo: str, dims: str, *, total_timesteps: int = DEFAULT_TOTAL_TIMESTEPS,
                   n_envs: int = 1) -> dict[str, Any]:
    """The from-scratch recipe's kwargs for ``algo`` (``RECIPE_ALGOS``) in 3D, plus its
    ``ProgressShaping`` weights; a fresh dict every call. The budget and copies do not change it."""
    algo, dims = algo.lower(), dims.lower()
    if algo not in RECIPE_ALGOS:
        raise ValueError(f"algo: the recipe covers {RECIPE_ALGOS}, got {algo!r}")
    if dims != "3d":
        raise ValueError(f"dims: the recipe is 3D only, got {dims!r}")
    return _recipe_ppo() if algo == "ppo" else _recipe_off_policy(algo)


def thesis_hparams(
    algo: str,
    dims: str,
    *,
    total_timesteps: int = DEFAULT_TOTAL_TIMESTEPS,
    n_envs: int = 1,
) -> dict[str, Any]:
    """SB3 kwargs for ``algo`` in ``dims`` ("2d"/"3d") after the thesis' listings.

    ``total_timesteps`` is the ``learn()`` budget the step-based schedules are mapped onto;
    ``n_envs`` splits PPO's rollout. A fresh dict (and fresh noise/schedule objects) every call.
    """
    algo, dims = algo.lower(), dims.lower()
    if algo not in LISTED_ALGOS:
        raise ValueError(f"algo: must be one of {LISTED_ALGOS}, got {algo!r}")
    if dims not in ("2d", "3d"):
        raise ValueError(f"dims: must be '2d' or '3d', got {dims!r}")
    if total_timesteps < 1:
        raise ValueError(f"total_timesteps: must be >= 1, got {total_timesteps}")
    if n_envs < 1:
        raise ValueError(f"n_envs: must be >= 1, got {n_envs}")
    if algo in _VALUE_BASED and dims == "3d":
        raise ValueError(f"dims: {algo} is discrete and 3D scenarios are continuous only; use '2d'")
    if algo in ("ddpg", "td3"):
        kwargs = _ddpg(dims)
        if algo == "td3":
            kwargs |= {"policy_delay": 2, "target_policy_noise": 0.2, "target_noise_clip": 0.5}
        return kwargs
    if algo == "sac":
        return _sac()
    if algo == "ppo":
        return _ppo(dims, total_timesteps, n_envs)
    return _value_based(algo, total_timesteps)

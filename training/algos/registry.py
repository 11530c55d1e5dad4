"""The algorithm registry: one :class:`AlgoSpec` per algorithm, read by train, export, evaluate
and sweep (and by nothing else that names algorithms).

| name | class | actions | export head | hyperparameters |
|---|---|---|---|---|
| ddpg | SB3 ``DDPG`` | continuous | ``actor`` | thesis listing 4.1 / 4.5 |
| td3 | SB3 ``TD3`` | continuous | ``actor`` | as DDPG + Fujimoto's TD3 terms |
| sac | SB3 ``SAC`` | continuous | ``sac_actor`` | listing 4.6 |
| ppo | SB3 ``PPO`` | continuous, discrete | ``on_policy`` | listing 4.4 / 4.7 |
| dqn | SB3 ``DQN`` | discrete | ``q`` | listing 4.2, plain network |
| d3qn | ``training.algos.D3QN`` | discrete | ``q`` | listing 4.2 |
| per | ``training.algos.PERDQN`` | discrete | ``q`` | listing 4.3 |
| vecppo | ``training.algos.VecPPO`` | continuous | ``on_policy`` | ``vecppo.DEFAULT_HPARAMS`` |

Export heads (``training.export_graph``): ``actor`` is a deterministic actor ending in tanh,
``sac_actor`` SAC's ``tanh(mean)``, both rescaled to the action Box; ``on_policy`` an
``ActorCriticPolicy``'s mean clipped to the Box (argmax of the logits when discrete); ``q`` the
Q-values and their argmax.

Adding an algorithm is one entry in ``_SPECS``: its class (SB3-compatible: ``cls(policy, venv,
seed=, device=, verbose=, tensorboard_log=, **hparams)``, ``learn(total_timesteps, callback=,
progress_bar=, tb_log_name=)``, ``save``, ``load``, ``num_timesteps``), the action kinds it trains
on, the export head that maps its policy to the ONNX outputs, a function ``(dims,
total_timesteps, n_envs) -> constructor kwargs`` (and its name, for the run's config.json),
whether it is rollout-based, and the constructor's policy argument if not ``"MlpPolicy"``.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

from stable_baselines3 import DDPG, DQN, PPO, SAC, TD3
from stable_baselines3.common.base_class import BaseAlgorithm

from training.algos.dqn_family import D3QN, PERDQN
from training.algos.hparams import thesis_hparams
from training.algos.vecppo import DEFAULT_HPARAMS as VECPPO_HPARAMS
from training.algos.vecppo import DEFAULT_N_ENVS
from training.algos.vecppo import VecPPO

ActionKind = Literal["continuous", "discrete"]
ExportHead = Literal["actor", "sac_actor", "on_policy", "q"]
EXPORT_HEADS: tuple[ExportHead, ...] = ("actor", "sac_actor", "on_policy", "q")
#: (dims "2d"/"3d", total_timesteps, n_envs) -> the class' constructor kwargs
HparamsFn = Callable[[str, int, int], dict[str, Any]]


@dataclass(frozen=True)
class AlgoSpec:
    """One algorithm: what trains it, on which actions, and how its policy is exported."""

    name: str
    cls: type[BaseAlgorithm]
    actions: tuple[ActionKind, ...]
    head: ExportHead
    hparams: HparamsFn
    #: rollout-based (PPO: a tiny budget shrinks ``n_steps``) or replay-based (the buffer shrinks)
    on_policy: bool = False
    #: where ``hparams`` comes from, recorded as a run's ``hparams_source``
    hparams_source: str = "training.algos.hparams.thesis_hparams"
    #: the policy argument of the constructor (an SB3 alias or an ``ActorCriticPolicy`` class)
    policy: str | type = "MlpPolicy"
    #: other spellings accepted by ``spec`` (kfrl-export's ``--algo perdqn``)
    aliases: tuple[str, ...] = ()
    #: environment copies when ``kfrl-train --n-envs`` is not given
    n_envs: int = 1

    def __post_init__(self) -> None:
        if not self.actions or any(a not in ("continuous", "discrete") for a in self.actions):
            raise ValueError(f"{self.name}: actions must be continuous and/or discrete, "
                             f"got {self.actions}")
        if self.head not in EXPORT_HEADS:
            raise ValueError(f"{self.name}: head must be one of {EXPORT_HEADS}, got {self.head!r}")

    def trains_on(self, actions: str) -> bool:
        return actions in self.actions


def _thesis(name: str) -> HparamsFn:
    def hparams(dims: str, total_timesteps: int, n_envs: int) -> dict[str, Any]:
        return thesis_hparams(name, dims, total_timesteps=total_timesteps, n_envs=n_envs)

    return hparams


def _vecppo(dims: str, total_timesteps: int, n_envs: int) -> dict[str, Any]:
    return copy.deepcopy(VECPPO_HPARAMS)


_SPECS: tuple[AlgoSpec, ...] = (
    AlgoSpec("ddpg", DDPG, ("continuous",), "actor", _thesis("ddpg")),
    AlgoSpec("td3", TD3, ("continuous",), "actor", _thesis("td3")),
    AlgoSpec("sac", SAC, ("continuous",), "sac_actor", _thesis("sac")),
    AlgoSpec("ppo", PPO, ("continuous", "discrete"), "on_policy", _thesis("ppo"), on_policy=True),
    AlgoSpec("dqn", DQN, ("discrete",), "q", _thesis("dqn")),
    AlgoSpec("d3qn", D3QN, ("discrete",), "q", _thesis("d3qn")),
    AlgoSpec("per", PERDQN, ("discrete",), "q", _thesis("per"),
             aliases=("perdqn", "per_dqn", "per-dqn")),
    AlgoSpec("vecppo", VecPPO, ("continuous",), "on_policy", _vecppo, on_policy=True,
             hparams_source="training.algos.vecppo.DEFAULT_HPARAMS", n_envs=DEFAULT_N_ENVS),
)

ALGO_SPECS: dict[str, AlgoSpec] = {s.name: s for s in _SPECS}
ALGOS: tuple[str, ...] = tuple(ALGO_SPECS)
CONTINUOUS_ALGOS: tuple[str, ...] = tuple(s.name for s in _SPECS if s.actions == ("continuous",))
DISCRETE_ALGOS: tuple[str, ...] = tuple(s.name for s in _SPECS if s.actions == ("discrete",))
_BY_NAME: dict[str, AlgoSpec] = {n: s for s in _SPECS for n in (s.name, *s.aliases)}


def spec(algo: str) -> AlgoSpec:
    """The spec of ``algo`` (a name or an alias, any case); ``ValueError`` names the choices."""
    try:
        return _BY_NAME[algo.lower()]
    except KeyError:
        raise ValueError(f"algo: must be one of {', '.join(ALGOS)}, got {algo!r}") from None


def algo_class(algo: str) -> type[BaseAlgorithm]:
    """The SB3(-compatible) class of ``algo``."""
    return spec(algo).cls

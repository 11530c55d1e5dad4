"""The algorithm registry: one :class:`AlgoSpec` per algorithm, read by train, export, evaluate
and sweep (and by nothing else that names algorithms).

| name | class | actions | export head | thesis hyperparameters | default in 3D | protocol |
|---|---|---|---|---|---|---|
| ddpg | SB3 ``DDPG`` | continuous | ``actor`` | listing 4.1 / 4.5 | protocol, 8 copies | 3D, 8 copies |
| td3 | SB3 ``TD3`` | continuous | ``actor`` | as DDPG + TD3's terms | protocol, 8 copies | 3D, 8 copies |
| sac | SB3 ``SAC`` | continuous | ``sac_actor`` | listing 4.6 | protocol, 8 copies, 100k | 3D, 8 copies |
| ppo | SB3 ``PPO`` | continuous, discrete | ``on_policy`` | listing 4.4 / 4.7 | recipe, 128 copies | 3D, 2D |
| dqn | SB3 ``DQN`` | discrete | ``q`` | listing 4.2, plain network | | |
| d3qn | ``training.algos.D3QN`` | discrete | ``q`` | listing 4.2 | | 2D |
| per | ``training.algos.PERDQN`` | discrete | ``q`` | listing 4.3 | | 2D, dueling |
| vecppo | ``VecPPO`` | continuous | ``on_policy`` | none | ``vecppo.DEFAULT_HPARAMS``, 512 copies, 3 M | |

"recipe" is the from-scratch recipe (``hparams.recipe_hparams`` with the ``recipe`` policy
classes and the ``ProgressShaping`` wrapper; docs/training.md, "SB3 algorithms from scratch"):
``kfrl-train``'s default where an algorithm has one for the scenario's dims, the thesis' listing
otherwise and under ``--hparams thesis`` (``AlgoSpec.hparam_set``). ``--hparams protocol`` is
the from-scratch set for the thesis protocol (``hparams.protocol_hparams``; 1000 episodes by
default; "protocol" above), where an algorithm has one for the dims. For SAC, TD3 and DDPG the
3D default *is* that protocol set (``_off_policy``): measured better than their recipe; SAC's
with a budget of its own (``SAC_DEFAULT_STEPS``).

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
import dataclasses
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

from stable_baselines3 import DDPG, DQN, PPO, SAC, TD3
from stable_baselines3.common.base_class import BaseAlgorithm

from onboard.contract import Scenario
from training.algos.dqn_family import D3QN, PERDQN
from training.algos.hparams import (
    PROTOCOL_OFF_POLICY_N_ENVS,
    protocol_hparams,
    recipe_hparams,
    thesis_hparams,
)
from training.algos.recipe import DirectionPolicy, DirectionSACPolicy, DirectionTD3Policy
from training.algos.vecppo import DEFAULT_HPARAMS as VECPPO_HPARAMS
from training.algos.vecppo import DEFAULT_N_ENVS
from training.algos.vecppo import VecPPO

ActionKind = Literal["continuous", "discrete"]
ExportHead = Literal["actor", "sac_actor", "on_policy", "q"]
EXPORT_HEADS: tuple[ExportHead, ...] = ("actor", "sac_actor", "on_policy", "q")
#: (dims "2d"/"3d", total_timesteps, n_envs) -> the class' constructor kwargs
HparamsFn = Callable[[str, int, int], dict[str, Any]]
HparamChoice = Literal["default", "thesis", "protocol"]
HPARAM_CHOICES: tuple[HparamChoice, ...] = ("default", "thesis", "protocol")
THESIS_SOURCE = "training.algos.hparams.thesis_hparams"
RECIPE_SOURCE = "training.algos.hparams.recipe_hparams"
PROTOCOL_SOURCE = "training.algos.hparams.protocol_hparams"
VECPPO_SOURCE = "training.algos.vecppo.DEFAULT_HPARAMS"


@dataclass(frozen=True)
class HparamSet:
    """One way to configure a run of an algorithm: constructor kwargs, policy, copies, budget."""

    #: (dims, total_timesteps, n_envs) -> constructor kwargs
    fn: HparamsFn
    #: recorded as a run's ``hparams_source``
    source: str
    policy: str | type = "MlpPolicy"
    #: environment copies when ``kfrl-train --n-envs`` is not given
    n_envs: int = 1
    #: budget in environment steps when neither ``--steps`` nor ``--episodes`` is given
    #: (0: the thesis' 1000 episodes)
    steps: int = 0
    #: ``reward_scale`` / ``progress_weight`` in the kwargs go to ``recipe.ProgressShaping``
    shaping: bool = False
    #: tracker behind the kf observation where the gates swing in 3D
    tracker_kind: str = "cv"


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
    hparams_source: str = THESIS_SOURCE
    #: the policy argument of the constructor (an SB3 alias or an ``ActorCriticPolicy`` class)
    policy: str | type = "MlpPolicy"
    #: other spellings accepted by ``spec`` (kfrl-export's ``--algo perdqn``)
    aliases: tuple[str, ...] = ()
    #: environment copies when ``kfrl-train --n-envs`` is not given
    n_envs: int = 1
    #: the from-scratch recipe: the default in 3D where given (``hparam_set``)
    recipe: HparamSet | None = None
    #: ``--hparams protocol``: from scratch for the thesis protocol, per dims
    protocol_3d: HparamSet | None = None
    protocol_2d: HparamSet | None = None

    def __post_init__(self) -> None:
        if not self.actions or any(a not in ("continuous", "discrete") for a in self.actions):
            raise ValueError(f"{self.name}: actions must be continuous and/or discrete, "
                             f"got {self.actions}")
        if self.head not in EXPORT_HEADS:
            raise ValueError(f"{self.name}: head must be one of {EXPORT_HEADS}, got {self.head!r}")

    def trains_on(self, actions: str) -> bool:
        return actions in self.actions

    def hparam_set(self, dims: str, choice: str = "default") -> HparamSet:
        """``default``: the recipe in 3D if the algorithm has one, else ``hparams``; ``thesis``:
        the thesis' listing (``ValueError`` for an algorithm without one, such as vecppo);
        ``protocol``: the from-scratch set for the thesis protocol in ``dims`` (``ValueError``
        where there is none)."""
        own = HparamSet(self.hparams, self.hparams_source, self.policy, self.n_envs)
        if choice == "protocol":
            hset = self.protocol_2d if dims == "2d" else self.protocol_3d
            if hset is None:
                raise ValueError(f"hparams: {self.name} has no protocol set in {dims}")
            return hset
        if choice == "thesis":
            if self.hparams_source != THESIS_SOURCE:
                raise ValueError(f"hparams: {self.name} has no thesis hyperparameters")
            return own
        if choice != "default":
            raise ValueError(f"hparams: must be one of {', '.join(HPARAM_CHOICES)}, got "
                             f"{choice!r}")
        return self.recipe if self.recipe is not None and dims == "3d" else own

    def run_defaults(self, sc: Scenario, choice: str = "default") -> dict[str, Any]:
        """What ``kfrl-train`` fills in when not given, under the ``choice`` set: copies, budget
        in steps (0: the thesis' 1000 episodes) and the kf observation's tracker."""
        hset = self.hparam_set(sc.dims, choice)
        swinging = sc.dims == "3d" and sc.gates == "dynamic"
        return {"n_envs": hset.n_envs, "steps": hset.steps,
                "tracker_kind": hset.tracker_kind if swinging else "cv"}


def _thesis(name: str) -> HparamsFn:
    def hparams(dims: str, total_timesteps: int, n_envs: int) -> dict[str, Any]:
        return thesis_hparams(name, dims, total_timesteps=total_timesteps, n_envs=n_envs)

    return hparams


def _recipe(name: str) -> HparamsFn:
    def hparams(dims: str, total_timesteps: int, n_envs: int) -> dict[str, Any]:
        return recipe_hparams(name, dims, total_timesteps=total_timesteps, n_envs=n_envs)

    return hparams


def _recipe_set(name: str, policy: type, n_envs: int, steps: int) -> HparamSet:
    return HparamSet(_recipe(name), RECIPE_SOURCE, policy, n_envs, steps, shaping=True,
                     tracker_kind="pendulum_ekf")


def _protocol(name: str) -> HparamsFn:
    def hparams(dims: str, total_timesteps: int, n_envs: int) -> dict[str, Any]:
        return protocol_hparams(name, dims, total_timesteps=total_timesteps, n_envs=n_envs)

    return hparams


def _protocol_set(name: str, policy: str | type, n_envs: int, dims: str) -> HparamSet:
    """A protocol set: the thesis' 1000 episodes by default, shaping, the recipe's tracker."""
    return HparamSet(_protocol(name), PROTOCOL_SOURCE, policy, n_envs, 0, shaping=True,
                     tracker_kind="pendulum_ekf" if dims == "3d" else "cv")


#: SAC's default budget in 3D, ~570 episodes of its 8 copies: trained on to the thesis' 1000
#: episodes, SAC drifts down held-out (docs/training.md, "SAC's default budget").
SAC_DEFAULT_STEPS = 100_000


def _off_policy(name: str, policy: type, default_steps: int = 0) -> dict[str, HparamSet]:
    """The 3D protocol set (few copies, many updates per env step, 1000 episodes), which is
    also the default in 3D, with ``default_steps`` as its budget where given: measured better
    from scratch than the 32-copy recipe (``hparams.recipe_hparams``, its base) for SAC, TD3 and
    DDPG (docs/training.md, "SB3 algorithms from scratch" and "SAC's default budget")."""
    protocol = _protocol_set(name, policy, PROTOCOL_OFF_POLICY_N_ENVS, "3d")
    default = dataclasses.replace(protocol, steps=default_steps) if default_steps else protocol
    return {"recipe": default, "protocol_3d": protocol}


def _vecppo(dims: str, total_timesteps: int, n_envs: int) -> dict[str, Any]:
    return copy.deepcopy(VECPPO_HPARAMS)


_SPECS: tuple[AlgoSpec, ...] = (
    AlgoSpec("ddpg", DDPG, ("continuous",), "actor", _thesis("ddpg"),
             **_off_policy("ddpg", DirectionTD3Policy)),
    AlgoSpec("td3", TD3, ("continuous",), "actor", _thesis("td3"),
             **_off_policy("td3", DirectionTD3Policy)),
    AlgoSpec("sac", SAC, ("continuous",), "sac_actor", _thesis("sac"),
             **_off_policy("sac", DirectionSACPolicy, SAC_DEFAULT_STEPS)),
    AlgoSpec("ppo", PPO, ("continuous", "discrete"), "on_policy", _thesis("ppo"), on_policy=True,
             recipe=_recipe_set("ppo", DirectionPolicy, 128, 1_000_000),
             protocol_3d=_protocol_set("ppo", DirectionPolicy, 16, "3d"),
             protocol_2d=_protocol_set("ppo", DirectionPolicy, 16, "2d")),
    AlgoSpec("dqn", DQN, ("discrete",), "q", _thesis("dqn")),
    AlgoSpec("d3qn", D3QN, ("discrete",), "q", _thesis("d3qn"),
             protocol_2d=_protocol_set("d3qn", "MlpPolicy", 4, "2d")),
    # listing 4.3's network is plain; the protocol's PER is the dueling double DQN with PER
    AlgoSpec("per", PERDQN, ("discrete",), "q", _thesis("per"),
             aliases=("perdqn", "per_dqn", "per-dqn"),
             protocol_2d=_protocol_set("per", "DuelingMlpPolicy", 4, "2d")),
    # In 3D: a budget (its 512 copies finish the thesis' 1000 episodes in ~80k steps, before it
    # has learnt anything) and the pendulum EKF on swinging gates; the learning rate anneals
    # over that budget (docs/training.md, "The fast trainer").
    AlgoSpec("vecppo", VecPPO, ("continuous",), "on_policy", _vecppo, on_policy=True,
             hparams_source=VECPPO_SOURCE, n_envs=DEFAULT_N_ENVS,
             recipe=HparamSet(_vecppo, VECPPO_SOURCE, "MlpPolicy", DEFAULT_N_ENVS, 3_000_000,
                              tracker_kind="pendulum_ekf")),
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


def load_model(algo: str, zip_path: str) -> BaseAlgorithm:
    """``algo``'s saved model from ``zip_path``, on the CPU.

    SB3 warns on every load of an n-step model (the off-policy defaults are 5-step) that
    ``n_steps`` "is ignored" because the saved replay buffer class is a custom one. The class it
    means is the ``NStepReplayBuffer`` it chose itself at construction, saved with
    ``n_steps`` and ``gamma`` in its kwargs, so the loaded buffer is n-step again: the warning
    is silenced here, for the load only.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"`n_steps=\d+` is ignored because a custom "
                                r"`replay_buffer_class` \(`NStepReplayBuffer`\)")
        return algo_class(algo).load(zip_path, device="cpu")

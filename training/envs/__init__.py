"""The KFRL Gymnasium environments: ``kfrl/Gates2D-v0`` and ``kfrl/Gates3D-v0``, plus the SB3
vector env that steps N copies of the same numpy core at once.

    import gymnasium as gym
    import training.envs  # registers the ids
    env = gym.make("kfrl/Gates3D-v0", gates="dynamic", start="random", observation="kf")
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

from onboard.contract import MAX_EPISODE_STEPS
from training.envs.core import FOV_NEAR_FIELD_M, EnvConfig, GatesCore
from training.envs.options import ENV_OPTIONS, env_kwargs, make_config
from training.envs.gates_env import GatesEnv
from training.envs.vec_env import GatesVecEnv

ENV_IDS = {"2d": "kfrl/Gates2D-v0", "3d": "kfrl/Gates3D-v0"}

for _dims, _id in ENV_IDS.items():
    if _id not in registry:
        register(
            id=_id,
            entry_point="training.envs.gates_env:GatesEnv",
            kwargs={"dims": _dims},
            max_episode_steps=MAX_EPISODE_STEPS,
        )

__all__ = [
    "ENV_IDS",
    "ENV_OPTIONS",
    "FOV_NEAR_FIELD_M",
    "EnvConfig",
    "GatesCore",
    "GatesEnv",
    "GatesVecEnv",
    "env_kwargs",
    "make_config",
]
